"""A run folder on disk: manifest.json, steps.jsonl, episodes.jsonl, summary.json.

Durability rule: a finished episode is appended as its step lines, then its episode line, each followed by a
flush and an fsync, from one process only. So after any interruption the episode log holds exactly the finished
episodes (a torn last line is the only possible damage), and step lines without an episode line are leftovers of
an episode that did not finish. Opening a folder to resume drops both kinds of leftover (rewriting the files
through a temporary name), so no episode is ever duplicated or half-logged.
"""

from __future__ import annotations

import datetime as _dt
import fcntl
import json
import os
from pathlib import Path
from typing import Any, Iterable, Sequence

from pydantic import ValidationError

from .records import EpisodeRecord, Manifest, StepRecord

MANIFEST, STEPS, EPISODES, SUMMARY = "manifest.json", "steps.jsonl", "episodes.jsonl", "summary.json"

# Episodes ended because the planner could not be reached are not results: --resume runs them again.
RERUN_ON_RESUME = frozenset({"server_unavailable"})


class RunFolderError(Exception):
    """A run folder that cannot be used as asked (exists without --resume, differs in config, is corrupt...)."""


def now_iso() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")


def write_json_atomic(path: Path, obj: Any) -> None:
    """Write JSON through a temporary name and rename it into place, so a reader never sees half a file."""
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "w", encoding="utf-8") as f:
        json.dump(obj, f, indent=2, sort_keys=False)
        f.write("\n")
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _write_lines_atomic(path: Path, lines: Iterable[str]) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "w", encoding="utf-8") as f:
        for line in lines:
            f.write(line if line.endswith("\n") else line + "\n")
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _read_jsonl(path: Path) -> list[tuple[str, dict]]:
    """(raw line, parsed object) for each line; a torn last line is dropped, damage elsewhere is an error."""
    if not path.exists():
        return []
    raw_lines = path.read_text(encoding="utf-8").splitlines()
    out = []
    for number, raw in enumerate(raw_lines, start=1):
        if not raw.strip():
            continue
        try:
            out.append((raw, json.loads(raw)))
        except json.JSONDecodeError as exc:
            if number == len(raw_lines):
                break  # the write that was interrupted
            raise RunFolderError(f"{path}: line {number} is not JSON ({exc.msg}); the log is damaged") from exc
    return out


def read_episodes(path: Path) -> list[EpisodeRecord]:
    """The finished episodes of a run folder's episodes.jsonl (a torn last line is ignored)."""
    records = []
    for number, (_, obj) in enumerate(_read_jsonl(path / EPISODES), start=1):
        try:
            records.append(EpisodeRecord.model_validate(obj))
        except ValidationError as exc:
            raise RunFolderError(f"{path / EPISODES}: record {number} is not an episode record: {exc}") from exc
    return records


def read_steps(path: Path) -> list[StepRecord]:
    return [StepRecord.model_validate(obj) for _, obj in _read_jsonl(path / STEPS)]


def read_manifest(path: Path) -> Manifest:
    file = path / MANIFEST
    if not file.exists():
        raise RunFolderError(f"{path} is not a run folder: no {MANIFEST}")
    try:
        return Manifest.model_validate_json(file.read_text(encoding="utf-8"))
    except ValidationError as exc:
        raise RunFolderError(f"{file} is not a run manifest: {exc}") from exc


class RunFolder:
    """The files of one run, opened for appending by the one process that owns the run."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self._lock = None
        self._steps = None
        self._episodes = None

    # -- opening

    def open(self, manifest: Manifest, *, resume: bool, result_keys: Sequence[str]) -> dict[int, EpisodeRecord]:
        """Create or resume the run; returns the finished episodes by index.

        result_keys are the config entries that decide what an episode's result is; resuming a folder whose
        manifest differs in any of them is refused (its episodes would not be comparable).
        """
        self.path.mkdir(parents=True, exist_ok=True)
        self._lock = open(self.path / ".lock", "w")
        try:
            return self._open_locked(manifest, resume, result_keys)
        except BaseException:
            self.close()
            raise

    def _open_locked(self, manifest: Manifest, resume: bool, result_keys: Sequence[str]) -> dict[int, EpisodeRecord]:
        try:
            fcntl.flock(self._lock.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError as exc:
            raise RunFolderError(f"{self.path} is being written by another run") from exc
        has_manifest = (self.path / MANIFEST).exists()
        has_logs = any((self.path / name).exists() for name in (STEPS, EPISODES))
        if not resume and (has_manifest or has_logs):
            raise RunFolderError(
                f"{self.path} already holds a run; pass --resume to continue it or choose another --out"
            )
        finished: dict[int, EpisodeRecord] = {}
        if resume and has_manifest:
            old = read_manifest(self.path)
            diffs = [
                f"{key}: {old.config.get(key)!r} -> {manifest.config.get(key)!r}"
                for key in result_keys
                if old.config.get(key) != manifest.config.get(key)
            ]
            if old.kind != manifest.kind:
                diffs.insert(0, f"planner kind: {old.kind!r} -> {manifest.kind!r}")
            if diffs:
                raise RunFolderError(f"cannot resume {self.path}: the run differs in " + "; ".join(diffs))
            manifest.created = old.created
            finished = self._recover()
        elif resume and has_logs:
            raise RunFolderError(f"{self.path} has logs but no {MANIFEST}; it is not a run this harness can resume")
        write_json_atomic(self.path / MANIFEST, manifest.model_dump(mode="json", by_alias=True))
        self._steps = open(self.path / STEPS, "a", encoding="utf-8")
        self._episodes = open(self.path / EPISODES, "a", encoding="utf-8")
        return finished

    def _recover(self) -> dict[int, EpisodeRecord]:
        """Keep only whole, final episodes and their steps; rewrite both logs if anything was dropped."""
        episode_lines = _read_jsonl(self.path / EPISODES)
        finished: dict[int, EpisodeRecord] = {}
        kept_episode_lines = []
        for raw, obj in episode_lines:
            record = EpisodeRecord.model_validate(obj)
            if record.failure_reason in RERUN_ON_RESUME:
                continue
            if record.index in finished:
                raise RunFolderError(f"{self.path / EPISODES}: episode {record.index} is logged twice")
            finished[record.index] = record
            kept_episode_lines.append(raw)
        step_lines = _read_jsonl(self.path / STEPS)
        kept_step_lines = [raw for raw, obj in step_lines if obj.get("episode") in finished]
        if len(kept_episode_lines) != len(episode_lines) or _has_torn_tail(self.path / EPISODES):
            _write_lines_atomic(self.path / EPISODES, kept_episode_lines)
        if len(kept_step_lines) != len(step_lines) or _has_torn_tail(self.path / STEPS):
            _write_lines_atomic(self.path / STEPS, kept_step_lines)
        return finished

    # -- appending

    def append(self, episode: EpisodeRecord, steps: Sequence[StepRecord]) -> None:
        """Log one finished episode durably: its steps first, then the line that marks it finished."""
        assert self._steps is not None and self._episodes is not None, "open() the run folder first"
        for step in steps:
            self._steps.write(step.model_dump_json() + "\n")
        self._steps.flush()
        os.fsync(self._steps.fileno())
        self._episodes.write(episode.model_dump_json() + "\n")
        self._episodes.flush()
        os.fsync(self._episodes.fileno())

    def write_summary(self, summary: dict) -> None:
        write_json_atomic(self.path / SUMMARY, summary)

    def update_manifest(self, manifest: Manifest) -> None:
        manifest.updated = now_iso()
        write_json_atomic(self.path / MANIFEST, manifest.model_dump(mode="json", by_alias=True))

    def close(self) -> None:
        for f in (self._steps, self._episodes, self._lock):
            if f is not None:
                f.close()
        self._steps = self._episodes = self._lock = None

    def __enter__(self) -> "RunFolder":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _has_torn_tail(path: Path) -> bool:
    if not path.exists() or path.stat().st_size == 0:
        return False
    with open(path, "rb") as f:
        f.seek(-1, os.SEEK_END)
        return f.read(1) != b"\n"

