"""The training run's settings: one TOML file (``configs/NAME.toml``) read into these models, field for field.

Every key has the seed's value as its default (§3.3 and appendix B, "Training and Compute"), so a config only
states what differs; unknown keys are errors that name the key. Relative paths are relative to the working
directory (the repository root), as every command in this repository is run from there. ``--data``, ``--out``, ``--max-steps`` and ``--base-model`` on
the command line override the file (``apply_overrides``).
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Literal, Optional, Sequence

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

# The language model's attention and MLP projections. The vision tower names its layers qkv / proj / linear_fc1 /
# linear_fc2 (and so does its merger), so these names never reach it; "all-linear" would.
LANGUAGE_MODEL_PROJECTIONS = ("q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "up_proj", "down_proj")


class ConfigError(ValueError):
    """A config file or override that cannot be used, with what is wrong."""


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True)


def _folders(value):
    """A dataset is one folder or a list of folders."""
    return [value] if isinstance(value, str) else value


class LoraSettings(_Section):
    r: int = Field(16, ge=1)
    alpha: float = Field(32, gt=0)
    dropout: float = Field(0.0, ge=0, lt=1)
    target_modules: list[str] = Field(default_factory=lambda: list(LANGUAGE_MODEL_PROJECTIONS))
    # Train the whole input embedding and lm_head (saved with the adapter) instead of only the visual-thought rows:
    # for a tiny base, whose matrices are small and whose pretraining never wrote most of the trace vocabulary.
    train_embeddings: bool = False

    @model_validator(mode="after")
    def _no_all_linear(self) -> "LoraSettings":
        if "all-linear" in self.target_modules:
            raise ValueError("target_modules must not be 'all-linear': it would put LoRA on the vision tower")
        return self


class OptimSettings(_Section):
    lr: float = Field(4e-5, gt=0)
    weight_decay: float = Field(0.0, ge=0)
    beta1: float = Field(0.9, ge=0, lt=1)
    beta2: float = Field(0.999, ge=0, lt=1)
    warmup_ratio: float = Field(0.08, ge=0, le=1)
    batch_size: int = Field(4, ge=1)  # examples per micro-batch (per process and forward)
    grad_accum: int = Field(16, ge=1)  # micro-batches per optimizer step, shared out among the processes
    epochs: float = Field(1.0, gt=0)
    max_steps: Optional[int] = Field(None, ge=1)  # optimizer steps; replaces the epoch count when set
    max_grad_norm: Optional[float] = Field(1.0, gt=0)
    # The vision tower's learning rate when it trains (train_vision_tower; LoRA: its trained copy), in every stage;
    # None: the stage's lr. A copy of whole weights at the LoRA's rate moves what the language model reads while the
    # binding is being learned (docs/training.md, R3T).
    vision_tower_lr: Optional[float] = Field(None, gt=0)


class CheckSettings(_Section):
    """What each finished stage is measured on, with the runtime that serves it (training/checks.py): the offline
    evaluation (first action executed in the simulator) and the alignment probe. Both are skipped when unset."""

    eval_data: list[str] = Field(default_factory=list)  # held-out dataset folders for `training evaluate`
    eval_limit: int = Field(100, ge=1)
    probe_data: list[str] = Field(default_factory=list)  # held-out folders whose traces carry thoughts (`always`)
    probe_limit: int = Field(60, ge=2)
    torch_threads: Optional[int] = Field(None, ge=1)

    _lists = field_validator("eval_data", "probe_data", mode="before")(lambda cls, v: _folders(v))


class StageConfig(_Section):
    """One SFT stage. Each starts from the weights the previous enabled stage ended with."""

    name: str = Field(..., pattern=r"^[a-z0-9][a-z0-9_\-]*$")
    data: Optional[list[str]] = None  # dataset folders (examples.jsonl), trained on together; default: the run's
    inject_targets: bool = False  # Stage 1: Z_gt replaces the input embeddings at the K pad positions
    lambda_vis: float = Field(0.0, ge=0)  # > 0 trains f_phi on 1 - cos(f_phi(H), Z_gt)
    lambda_trace: float = Field(1.0, ge=0)
    enabled: bool = True
    epochs: Optional[float] = Field(None, gt=0)  # default: optim.epochs
    max_steps: Optional[int] = Field(None, ge=1)  # default: optim.max_steps
    lr: Optional[float] = Field(None, gt=0)  # default: optim.lr

    _data_list = field_validator("data", mode="before")(lambda cls, v: _folders(v))

    @property
    def needs_visual_targets(self) -> bool:
        return self.inject_targets or self.lambda_vis > 0


def seed_curriculum() -> list[StageConfig]:
    """The seed's three stages (§3.3, appendix B "Training and Compute")."""
    return [
        StageConfig(name="comprehension", inject_targets=True, lambda_vis=0.0),
        StageConfig(name="generation", lambda_vis=5.0),
        StageConfig(name="adaptive", lambda_vis=5.0),
    ]


class TrainConfig(_Section):
    name: str = Field("apivot", pattern=r"^[A-Za-z0-9][A-Za-z0-9._\-]*$", max_length=128)
    # A planner checkpoint folder (its base model, f_phi and K are used), a Hugging Face model folder, or a hub id
    # (read from the local cache only).
    base_model: str = "Qwen/Qwen3-VL-8B-Instruct"
    out: str = "runs/apivot"
    data: Optional[list[str]] = None  # dataset folders of every stage without its own `data`
    prompt_style: Literal["apivot", "text"] = "apivot"
    prompt_template: Literal["seed", "compact"] = "seed"  # the instructions' wording (planner.prompts)
    # What later tokens read at a thought's pads (planner.decoding): "none" or "projected" (Z = f_phi(H) fed back).
    latent_feedback: Literal["none", "projected"] = "none"
    num_latent_tokens: int = Field(16, ge=1, le=256)  # K; must be a perfect square (Z_gt is pooled to sqrt K x sqrt K)
    seed: int = 0
    # true: train every language-model weight (embeddings and lm_head included, never the vision tower) and save a
    # plain base model folder; false: LoRA + the new token rows.
    full_finetune: bool = False
    # The vision tower trains too. With full_finetune (building a base, the role of VLM pretraining) the tower itself
    # trains, so no stage of that run may need visual targets. With LoRA a trained copy of the tower is saved in the
    # adapter (PEFT modules_to_save) and the base's own tower stays frozen beside it: Z_gt is still that frozen
    # encoder's output (seed 3.2), while the planner's observations go through the trained copy.
    train_vision_tower: bool = False
    f_phi_hidden: Optional[int] = Field(None, ge=1)  # a new f_phi (base without one): None = one Linear
    visual_target_size: Optional[int] = Field(None, ge=32)  # future images resized to this square before encoding
    visual_targets_cache: Optional[str] = None  # default: <out>/run/visual_targets
    device: str = "auto"  # auto: cuda when present, else cpu
    dtype: Literal["auto", "float32", "bfloat16"] = "auto"  # auto: bfloat16 on cuda, float32 on cpu
    gradient_checkpointing: Optional[bool] = None  # None: on for cuda, off for cpu
    save_every: int = Field(50, ge=1)  # optimizer steps between resumable saves
    num_workers: int = Field(0, ge=0)  # DataLoader workers that collate batches
    torch_threads: Optional[int] = Field(None, ge=1)  # CPU threads of torch (None: torch's default)
    lora: LoraSettings = Field(default_factory=LoraSettings)
    optim: OptimSettings = Field(default_factory=OptimSettings)
    checks: CheckSettings = Field(default_factory=CheckSettings)
    stages: list[StageConfig] = Field(default_factory=seed_curriculum)

    _data_list = field_validator("data", mode="before")(lambda cls, v: _folders(v))

    @model_validator(mode="after")
    def _consistent(self) -> "TrainConfig":
        if round(self.num_latent_tokens**0.5) ** 2 != self.num_latent_tokens:
            raise ValueError(f"num_latent_tokens must be a perfect square, got {self.num_latent_tokens}")
        names = [s.name for s in self.stages]
        if len(set(names)) != len(names):
            raise ValueError(f"stage names must be unique, got {names}")
        if not self.stages:
            raise ValueError("at least one stage is needed")
        if self.optim.vision_tower_lr is not None and not self.train_vision_tower:
            raise ValueError("optim.vision_tower_lr is set but the vision tower does not train (train_vision_tower = false)")
        for stage in self.stages:
            if self.train_vision_tower and self.full_finetune and stage.needs_visual_targets:
                raise ValueError(
                    f"stage {stage.name!r}: visual targets come from the vision tower, so a full fine-tune cannot "
                    "train it at the same time (train_vision_tower = false, or LoRA, which trains a copy)"
                )
            if self.prompt_style == "text" and stage.needs_visual_targets:
                raise ValueError(
                    f"stage {stage.name!r}: the text prompt style has no visual thoughts, so inject_targets must be "
                    "false and lambda_vis 0"
                )
        return self

    # ---- derived -------------------------------------------------------------------------------------------------
    def stage_data(self, stage: StageConfig) -> list[Path]:
        folders = stage.data or self.data
        if not folders:
            raise ConfigError(f"stage {stage.name!r} has no data folder: set `data` (or the stage's `data`) or --data")
        return [Path(f) for f in folders]

    def stage_epochs(self, stage: StageConfig) -> float:
        return stage.epochs if stage.epochs is not None else self.optim.epochs

    def stage_max_steps(self, stage: StageConfig) -> Optional[int]:
        return stage.max_steps if stage.max_steps is not None else self.optim.max_steps

    def stage_lr(self, stage: StageConfig) -> float:
        return stage.lr if stage.lr is not None else self.optim.lr

    @property
    def out_dir(self) -> Path:
        return Path(self.out)

    @property
    def cache_dir(self) -> Path:
        return Path(self.visual_targets_cache) if self.visual_targets_cache else self.out_dir / "run" / "visual_targets"


def load_config(path: str | Path) -> TrainConfig:
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: config file not found")
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML ({exc})") from exc
    try:
        return TrainConfig.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(f"{path}: {_describe(exc)}") from exc


def apply_overrides(
    config: TrainConfig,
    *,
    data: Optional[Sequence[str]] = None,
    out: Optional[str] = None,
    max_steps: Optional[int] = None,
    base_model: Optional[str] = None,
) -> TrainConfig:
    """The command line's overrides: ``data`` replaces every stage's dataset, ``max_steps`` every stage's length."""
    update: dict = {}
    if out is not None:
        update["out"] = out
    if base_model is not None:
        update["base_model"] = base_model
    if data:
        update["data"] = list(data)
        update["stages"] = [s.model_copy(update={"data": None}) for s in config.stages]
    if max_steps is not None:
        if max_steps < 1:
            raise ConfigError(f"--max-steps must be >= 1, got {max_steps}")
        update["stages"] = [s.model_copy(update={"max_steps": max_steps}) for s in update.get("stages", config.stages)]
    try:
        return TrainConfig.model_validate({**config.model_dump(), **{k: _dump(v) for k, v in update.items()}})
    except ValidationError as exc:
        raise ConfigError(_describe(exc)) from exc


def _dump(value):
    if isinstance(value, list):
        return [v.model_dump() if isinstance(v, BaseModel) else v for v in value]
    return value


def _describe(exc: ValidationError) -> str:
    parts = []
    for error in exc.errors():
        where = ".".join(str(p) for p in error["loc"]) or "config"
        parts.append(f"{where}: {error['msg']}")
    return "; ".join(parts)
