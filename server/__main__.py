"""``python -m server --checkpoint DIR [--checkpoint NAME=DIR ...]`` serves; ``python -m server openapi`` writes the schema.

Every option is a field of ``ServerConfig`` (same name, same default).
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import List, Optional

import typer
import yaml

from .app import create_app, openapi_schema
from .config import API_KEY_ENV, CheckpointSpec, ServerConfig
from .serving import build_server

DEFAULTS = ServerConfig()
cli = typer.Typer(add_completion=False, no_args_is_help=False, help=__doc__)


@cli.callback(invoke_without_command=True)
def serve(
    ctx: typer.Context,
    checkpoint: List[str] = typer.Option(
        [], "--checkpoint", help="A checkpoint folder, or NAME=DIR; repeatable. The first is the default planner."
    ),
    host: str = typer.Option(DEFAULTS.host, help="Address to bind (loopback by default)."),
    port: int = typer.Option(DEFAULTS.port, help="Port to bind."),
    api_key: Optional[str] = typer.Option(
        None, envvar=API_KEY_ENV, help=f"Require 'Authorization: Bearer KEY' on every route but /health (or ${API_KEY_ENV})."
    ),
    max_body_bytes: int = typer.Option(DEFAULTS.max_body_bytes, help="Request body limit (413 beyond it)."),
    max_image_bytes: int = typer.Option(DEFAULTS.max_image_bytes, help="Decoded image file limit (400 beyond it)."),
    max_image_pixels: int = typer.Option(DEFAULTS.max_image_pixels, help="Image width x height limit (400 beyond it)."),
    queue_size: int = typer.Option(DEFAULTS.queue_size, help="Calls admitted per planner, running or waiting (503 beyond)."),
    request_timeout_s: float = typer.Option(DEFAULTS.request_timeout_s, help="Seconds from arrival to a 504."),
    log_level: str = typer.Option(DEFAULTS.log_level, help="uvicorn / server log level."),
    torch_threads: Optional[int] = typer.Option(
        DEFAULTS.torch_threads, help="torch intra-op threads, set before planners load (default: torch's, one per core)."
    ),
    max_batch_size: int = typer.Option(
        DEFAULTS.max_batch_size,
        help="Model planners: calls decoded together, sharing each forward (in-flight batching); 1: one at a time. "
        "Batched steps run eagerly (--compile-decode compiles the batch-1 step only).",
    ),
    compile_decode: bool = typer.Option(
        DEFAULTS.compile_decode,
        help="Compile model planners' decode step (one token, one visual thought) with torch.compile at warm-up (slower start, faster "
        "decoding; on a CPU it needs a C++ compiler, and without one the step stays eager; on CUDA the step is captured in CUDA "
        "graphs).",
    ),
    device: str = typer.Option(DEFAULTS.device, help="Model planners' device: auto (cuda when present, else cpu), cpu, cuda, cuda:N."),
    dtype: str = typer.Option(
        DEFAULTS.dtype, help="Model planners' weights: auto (bfloat16 on cuda, float32 on cpu), float32, bfloat16, float16."
    ),
    attn_implementation: str = typer.Option(
        DEFAULTS.attn_implementation,
        help="Attention kernel of model planners (transformers'): sdpa, eager, flash_attention_2, flash_attention_3, flex_attention.",
    ),
    share_base: bool = typer.Option(
        DEFAULTS.share_base,
        help="Model planners whose manifests name the same base load it once and keep their LoRA adapters unmerged "
        "(one copy of an 8B's weights for several adapters; each step pays the adapter's extra matmuls).",
    ),
    max_prompt_tokens: Optional[int] = typer.Option(
        DEFAULTS.max_prompt_tokens,
        help="Model planners: prompt tokens a request may bring, image included (422 prompt_too_long beyond, before "
        "any forward). Default: the model's context less the request's max_new_tokens.",
    ),
    decode_workers: int = typer.Option(DEFAULTS.decode_workers, help="Images decoded at once (after admission)."),
    header_timeout_s: float = typer.Option(DEFAULTS.header_timeout_s, help="Seconds a request's headers may take (408)."),
    body_timeout_s: float = typer.Option(DEFAULTS.body_timeout_s, help="Seconds its body may take after them (408)."),
    keep_alive_s: float = typer.Option(DEFAULTS.keep_alive_s, help="Seconds an idle kept-alive connection stays open."),
    max_connections: int = typer.Option(DEFAULTS.max_connections, help="Open connections (503 beyond, uvicorn's)."),
    shutdown_grace_s: float = typer.Option(
        DEFAULTS.shutdown_grace_s,
        help="On SIGTERM/SIGINT: seconds admitted calls get to finish; those left get 503 shutting_down.",
    ),
    verify_checkpoints: bool = typer.Option(
        DEFAULTS.verify_checkpoints,
        help="Check every checkpoint's files against the hash manifest written when it was saved (slower start).",
    ),
    heap_trim_s: float = typer.Option(
        DEFAULTS.heap_trim_s,
        help="Seconds between returns of freed heap memory to the OS while calls end (glibc malloc_trim; 0: never).",
    ),
) -> None:
    if ctx.invoked_subcommand is not None:
        return
    if not checkpoint:
        raise typer.BadParameter("give at least one --checkpoint DIR", param_hint="--checkpoint")
    config = ServerConfig(
        checkpoints=[CheckpointSpec.parse(c) for c in checkpoint],
        host=host,
        port=port,
        api_key=api_key,
        max_body_bytes=max_body_bytes,
        max_image_bytes=max_image_bytes,
        max_image_pixels=max_image_pixels,
        queue_size=queue_size,
        request_timeout_s=request_timeout_s,
        log_level=log_level,
        torch_threads=torch_threads,
        max_batch_size=max_batch_size,
        compile_decode=compile_decode,
        device=device,
        dtype=dtype,
        attn_implementation=attn_implementation,
        share_base=share_base,
        max_prompt_tokens=max_prompt_tokens,
        decode_workers=decode_workers,
        header_timeout_s=header_timeout_s,
        body_timeout_s=body_timeout_s,
        keep_alive_s=keep_alive_s,
        max_connections=max_connections,
        shutdown_grace_s=shutdown_grace_s,
        verify_checkpoints=verify_checkpoints,
        heap_trim_s=heap_trim_s,
    )
    try:
        app = create_app(config)
    except ValueError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2)
    logging.basicConfig(level=log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    server = build_server(app, config)
    service = app.state.service

    def stop(message: str) -> None:
        typer.echo(f"error: {message}", err=True)
        server.should_exit = True

    service.on_load_failure = stop
    server.run()  # after a drain uvicorn re-raises the SIGTERM / SIGINT it caught: status 143 / 130 in a shell
    if service.load_error is not None or not server.started:
        raise typer.Exit(1)


@cli.command()
def openapi(out: Path = typer.Option(Path("openapi.yaml"), help="Where to write the schema.")) -> None:
    """Write the OpenAPI schema generated from the app (no checkpoint needed)."""
    out.write_text(openapi_yaml())
    typer.echo(f"wrote {out}")


def openapi_yaml() -> str:
    """The schema of both modes: the bearer key is optional (a server's own /openapi.json states its mode)."""
    return yaml.safe_dump(openapi_schema(create_app(), "either"), sort_keys=False, allow_unicode=True)


if __name__ == "__main__":
    cli()
