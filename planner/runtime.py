"""``ModelPlanner``: a Qwen3-VL checkpoint behind the ``Planner`` interface the server hosts.

A request becomes the checkpoint's prompt (``planner.prompts``), chat-templated with the image as the user turn's
first item; ``planner.decoding`` writes the trace; ``planner.grammar`` parses it into steps and validated actions.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import Callable, Optional

import torch
from PIL import Image

from apivot_client.models import PRIMITIVE_OPS, PlannerInfo, PlanRequest, SceneObject, Usage

from .batching import BatchEngine
from .decoding import Decoder
from .policy import DecodeOutput, DecodeSettings
from .errors import PlanRequestError, PromptTooLong
from .grammar import parse_output
from .interface import Planner, PlanResult, check_deadline
from .latent import encode_latent, encode_visual_targets
from .manifest import Manifest, content_hash
from .modeling import PlannerModel, SharedBases, load_planner_model
from .prompts import build_prompt, listed_points, occupants_by_target, restatement_completion


class ModelPlanner(Planner):
    kind = "model"

    def __init__(
        self,
        name: str,
        checkpoint_dir: Path,
        manifest: Manifest,
        bundle: PlannerModel,
        *,
        compile_decode: bool = False,
        max_prompt_tokens: Optional[int] = None,
        max_batch_size: int = 1,
    ):
        self.name = name
        self.max_prompt_tokens = max_prompt_tokens
        self.checkpoint_dir = checkpoint_dir
        self.manifest = manifest
        self.bundle = bundle
        self.decoder = Decoder(bundle, compile_step=compile_decode)
        # max_batch_size > 1: up to that many calls decode together (planner.batching); 1: one at a time, alone.
        self.engine = BatchEngine(self.decoder, max_batch_size) if max_batch_size > 1 else None
        self.concurrency = max_batch_size
        self._encode_lock = threading.Lock()  # the tokenizer is not safe to call from several threads at once
        self._info = PlannerInfo(
            name=name,
            kind=self.kind,
            checkpoint=manifest.name,  # the checkpoint as named by its manifest (a server path differs by machine)
            base_model=manifest.base_model,
            adapter=manifest.adapter,
            num_latent_tokens=manifest.num_latent_tokens,
            prompt_style=manifest.prompt_style,
            prompt_template=manifest.prompt_template,
            hash=content_hash(checkpoint_dir),
        )

    @classmethod
    def from_checkpoint(
        cls,
        checkpoint_dir: str | Path,
        manifest: Optional[Manifest] = None,
        *,
        name: Optional[str] = None,
        device: Optional[str | torch.device] = None,
        dtype: Optional[str | torch.dtype] = None,
        allow_download: bool = False,
        compile_decode: bool = False,
        attn_implementation: Optional[str] = None,
        max_prompt_tokens: Optional[int] = None,
        max_batch_size: int = 1,
        bases: Optional[SharedBases] = None,
    ) -> "ModelPlanner":
        """Load a model checkpoint; nothing is downloaded unless ``allow_download``. ``device`` / ``dtype``: as
        ``planner.modeling.select_device`` reads them; ``attn_implementation``: transformers' attention kernel;
        ``compile_decode``: compile the decode step at ``warmup`` (see ``planner.decoding``); ``max_prompt_tokens``:
        see ``prompt_token_limit``; ``max_batch_size``: how many calls decode together in one batch; ``bases``: base
        models shared with other planners (``planner.modeling.SharedBases``; the adapter stays unmerged)."""
        checkpoint_dir = Path(checkpoint_dir)
        manifest = manifest or Manifest.load(checkpoint_dir)
        bundle = load_planner_model(
            checkpoint_dir, manifest, device=device, dtype=dtype, allow_download=allow_download,
            attn_implementation=attn_implementation, bases=bases,
        )
        return cls(
            name or manifest.name,
            checkpoint_dir,
            manifest,
            bundle,
            compile_decode=compile_decode,
            max_prompt_tokens=max_prompt_tokens,
            max_batch_size=max_batch_size,
        )

    def close(self) -> None:
        if self.engine is not None:
            self.engine.close()

    def info(self) -> PlannerInfo:
        return self._info

    def warmup(self) -> None:
        """Prefill, one visual-thought chunk, one token (and the step's compilation, when asked for) and a short plan,
        so the first request pays no first-call cost."""
        request = PlanRequest(
            goal="Place bowl_1 inside minifridge_1.",
            image="-",
            objects=[SceneObject(name="bowl_1", point=(500, 500)), SceneObject(name="minifridge_1", point=(800, 400))],
            max_new_tokens=4,
        )
        batch = self.decoder.encode_prompt(Image.new("RGB", (64, 64)), self.prompt(request))
        self.decoder.warmup(batch)
        self._result(request, self.decoder.decode(batch, settings_for(request)), 0.0)  # whatever max_prompt_tokens is
        if self.engine is not None:
            self.decoder.decode(batch, settings_for(request), engine=self.engine)

    def prompt(self, request: PlanRequest) -> str:
        return build_prompt(
            self.bundle.prompt_style,  # type: ignore[arg-type]
            goal=request.goal,
            objects=request.objects,
            constraints=request.constraints,
            n_arms=request.n_arms,
            actions=request.actions,
            template=self.bundle.prompt_template,  # type: ignore[arg-type]
        )

    def restated_point_ids(self, request: PlanRequest) -> dict[str, tuple[int, ...]]:
        """The tokens that complete each object's restatement: ``u, v]``, its point as the prompt lists it, then
        for a checkpoint that restates occupants, what the request's facts put in or on it."""
        encode = self.bundle.tokenizer
        held = occupants_by_target(request.objects, request.constraints) if self.manifest.restated_occupants else None
        return {
            name: tuple(encode(restatement_completion(point, None if held is None else held.get(name, [])),
                               add_special_tokens=False)["input_ids"])
            for name, point in listed_points(request.objects).items()
        }

    @property
    def context_tokens(self) -> int:
        return self.bundle.model.config.text_config.max_position_embeddings

    def prompt_token_limit(self, request: PlanRequest) -> int:
        """The most prompt tokens (image tokens included) a request may bring: ``max_prompt_tokens`` when set, else
        the model's context less the request's generation budget (``max_new_tokens``)."""
        if self.max_prompt_tokens is not None:
            return self.max_prompt_tokens
        return self.context_tokens - request.max_new_tokens

    def plan(
        self,
        request: PlanRequest,
        image: Image.Image,
        *,
        deadline: Optional[float] = None,
        cancelled: Optional[threading.Event] = None,
        oracle_images: Optional[list[Image.Image]] = None,
        on_event: Optional[Callable[[str, dict], None]] = None,
    ) -> PlanResult:
        started = time.perf_counter()
        with self._encode_lock:
            batch = self.decoder.encode_prompt(image, self.prompt(request))
            restated = self.restated_point_ids(request) if self.manifest.restated_points else None
        check_deadline(deadline, cancelled)
        prompt_tokens, limit = int(batch["input_ids"].shape[1]), self.prompt_token_limit(request)
        if prompt_tokens > limit:  # before any forward: the prefill's cost grows with the square of the length
            raise PromptTooLong(
                f"the prompt is {prompt_tokens} tokens (image included), over this planner's limit of {limit}; "
                "send fewer or shorter constraints and objects, or a smaller max_new_tokens"
            )
        oracle_latents = self.oracle_latents(oracle_images) if request.mode == "oracle" else None
        preprocess_ms = (time.perf_counter() - started) * 1e3
        out = self.decoder.decode(batch, settings_for(request, restated), deadline=deadline, cancelled=cancelled,
                                  oracle_latents=oracle_latents, engine=self.engine, on_event=on_event)
        return self._result(request, out, preprocess_ms)

    def oracle_latents(self, images: Optional[list[Image.Image]]) -> torch.Tensor:
        """Z_gt [M, K, d] of the oracle's future images: this checkpoint's own vision tower, pooled to K exactly as
        its training targets were (``planner.latent.encode_visual_targets``)."""
        if not images:
            raise PlanRequestError("mode 'oracle' needs at least one future image", field="oracle_images")
        bundle = self.bundle
        z = encode_visual_targets(bundle.model, bundle.processor, images, k=bundle.num_latent_tokens,
                                  size=bundle.visual_target_size)
        return z.to(bundle.device, bundle.dtype)

    def _result(self, request: PlanRequest, out: DecodeOutput, preprocess_ms: float) -> PlanResult:
        parsed = parse_output(
            out.text,
            [o.name for o in request.objects],
            style=self.bundle.prompt_style,  # type: ignore[arg-type]
            allowed_ops=request.actions or PRIMITIVE_OPS,
        )
        span = self.bundle.num_latent_tokens + 2
        usage = Usage(
            prompt_tokens=out.prompt_tokens,
            image_tokens=out.image_tokens,
            reasoning_tokens=out.reasoning_tokens,
            visual_thought_tokens=span * len(out.visual_thoughts),
            visual_thoughts=len(out.visual_thoughts),
            oracle_visual_thoughts=sum(vt.oracle for vt in out.visual_thoughts),
            answer_tokens=out.answer_tokens,
            completion_tokens=out.reasoning_tokens + out.answer_tokens,
        )
        latents = None
        if request.return_latents:
            latents = [encode_latent(vt.latent_state, step=vt.step) for vt in out.visual_thoughts]
        return PlanResult(
            trace=out.text,
            steps=parsed.steps,
            actions=parsed.actions,
            invalid_actions=parsed.invalid_actions,
            finish_reason=out.finish_reason,
            usage=usage,
            preprocess_ms=preprocess_ms,
            prefill_ms=out.prefill_ms,
            decode_ms=out.decode_ms,
            seed=out.seed,
            latents=latents,
        )


def settings_for(request: PlanRequest, restated_point_ids: Optional[dict[str, tuple[int, ...]]] = None) -> DecodeSettings:
    return DecodeSettings(
        mode=request.mode,
        max_new_tokens=request.max_new_tokens,
        max_reasoning_tokens=request.max_reasoning_tokens,
        temperature=request.temperature,
        top_p=request.top_p,
        seed=request.seed,
        restated_point_ids=restated_point_ids,
    )
