"""An output folder belongs to one run: a lock for the run's life, the run's identity, complete checkpoints.

- `OutputDirLock`: `output_dir/.hf_s4dm.lock`, an advisory `flock` held for the life of the run, and in the file
  who holds it (pid, host, start time, command). A second run into a live run's folder stops at once and names
  the other run. The kernel drops the lock when its process dies, however it dies (kill -9 included): a lock
  file left behind by a dead process is stale, and the next run takes it over and says so.
- `run.json`: what the folder holds: the dataset (id, config, content fingerprint, size), the model type and
  its architecture. A run into a folder whose identity differs stops before training (`check_identity`).
- Checkpoints are written into `.partial-checkpoint-N/` and renamed to `checkpoint-N/` once complete
  (`DecisionTrainer._save_checkpoint`); `last_complete_checkpoint` resumes from the newest checkpoint whose
  files are all there and readable, and says which ones it skipped.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import socket
import sys
import time
import zipfile
from pathlib import Path
from typing import Any

from transformers.trainer_utils import PREFIX_CHECKPOINT_DIR

logger = logging.getLogger(__name__)

LOCK_FILE = ".hf_s4dm.lock"
IDENTITY_FILE = "run.json"
STAGING_PREFIX = ".partial-"  # a checkpoint folder being written; never matched by checkpoint-* globs
OVERWRITE_HINT = "use --overwrite_output_dir, or another --output_dir"

# Config fields that decide the shape and meaning of a model's weights (those a config has).
ARCHITECTURE_KEYS = (
    "model_type", "state_dim", "act_dim", "hidden_size", "n_layer", "d_state", "mode", "token_layout",
    "prenorm", "embed_layer_norm", "activation", "action_tanh", "max_ep_len", "max_length", "n_head",
    "n_positions", "n_inner", "context_steps",
)  # fmt: skip


class OutputDirInUse(RuntimeError):
    """Another live run holds the output folder."""


class OutputDirLock:
    """The lock of `output_dir` for the life of one run (a context manager; see the module docstring)."""

    def __init__(self, output_dir: str | os.PathLike) -> None:
        self.output_dir = Path(output_dir)
        self.path = self.output_dir / LOCK_FILE
        self._fd: int | None = None

    def acquire(self) -> OutputDirLock:
        import fcntl

        self.output_dir.mkdir(parents=True, exist_ok=True)
        while True:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = _read_holder(fd)
                os.close(fd)
                raise OutputDirInUse(
                    f"{self.output_dir} is in use by another run ({_describe(holder)}); two runs in one folder "
                    "overwrite each other's checkpoints and logs. Wait for it to finish, or pass another "
                    "--output_dir"
                ) from None
            # The holder before us may have removed the file after we opened it: then ours is a lock on nothing.
            try:
                same = os.fstat(fd).st_ino == os.stat(self.path).st_ino
            except FileNotFoundError:
                same = False
            if same:
                break
            os.close(fd)
        stale = _read_holder(fd)
        if stale:
            logger.warning(
                "%s: took over the lock left by %s, which is no longer running (it did not exit cleanly)",
                self.output_dir, _describe(stale),
            )  # fmt: skip
        me = {
            "pid": os.getpid(),
            "host": socket.gethostname(),
            "started": time.strftime("%Y-%m-%d %H:%M:%S"),
            "command": " ".join([os.path.basename(sys.argv[0]), *sys.argv[1:]])[:500],
        }
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps(me).encode(), 0)
        self._fd = fd
        return self

    def release(self) -> None:
        import fcntl

        if self._fd is None:
            return
        try:
            self.path.unlink(missing_ok=True)  # while still holding it: nobody sees a lock file of a finished run
        finally:
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None

    def __enter__(self) -> OutputDirLock:
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()


def _read_holder(fd: int) -> dict[str, Any]:
    try:
        return json.loads(os.pread(fd, 4096, 0).decode() or "{}")
    except (ValueError, UnicodeDecodeError):
        return {}


def _describe(holder: dict[str, Any]) -> str:
    if not holder:
        return "a process that wrote nothing yet"
    return (
        f"pid {holder.get('pid')} on {holder.get('host')}, started {holder.get('started')}: "
        f"{holder.get('command')}"
    )


# ---------------------------------------------------------------------------------------------- identity


def architecture(config: Any) -> dict[str, Any]:
    """The architecture fields of a model config (`ARCHITECTURE_KEYS` that it has)."""
    values = config.to_dict() if hasattr(config, "to_dict") else dict(config)
    return {k: values[k] for k in ARCHITECTURE_KEYS if k in values}


def run_identity(dataset: dict[str, Any], config: Any) -> dict[str, Any]:
    """What `run.json` records: the dataset (id, config, fingerprint, episodes, steps) and the architecture."""
    return {"dataset": dataset, "architecture": architecture(config)}


def write_identity(output_dir: str | os.PathLike, identity: dict[str, Any]) -> None:
    path = Path(output_dir) / IDENTITY_FILE
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(identity, indent=1), encoding="utf-8")
    os.replace(tmp, path)


def read_identity(folder: str | os.PathLike) -> dict[str, Any] | None:
    path = Path(folder) / IDENTITY_FILE
    if not path.is_file():
        return None
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not valid JSON ({exc.msg}); {OVERWRITE_HINT}") from exc


def _config_of(checkpoint: Path) -> dict[str, Any] | None:
    try:
        return json.loads((checkpoint / "config.json").read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError):
        return None


def check_identity(folder: str | os.PathLike, identity: dict[str, Any]) -> None:
    """Raises ValueError, before any training, when `folder` (an output folder, or a checkpoint-N in one) holds
    a run of another dataset or another architecture than `identity`, naming what differs and what to do.

    Reads the run's `run.json`; for a run written before it existed, the architecture of the folder's
    config.json (its dataset then cannot be checked, and a warning says so).
    """
    where = Path(folder)
    run = where.parent if _checkpoint_step(where) is not None else where
    recorded = read_identity(run)
    if recorded is None:
        config = _config_of(where) or _config_of(run)
        if config is None:
            return
        recorded = {"architecture": architecture(config)}
        logger.warning("%s: no %s (an older run); its dataset cannot be checked", run, IDENTITY_FILE)
    problems = []
    old, new = recorded.get("dataset") or {}, identity["dataset"]
    if old and (old.get("fingerprint"), old.get("id"), old.get("config")) != (
        new.get("fingerprint"), new.get("id"), new.get("config"),
    ):  # fmt: skip
        problems.append(
            f"its dataset is {old.get('id')}"
            + (f" ({old.get('config')})" if old.get("config") else "")
            + f", {old.get('episodes')} episodes, fingerprint {old.get('fingerprint')}; this run's is {new.get('id')}"
            + (f" ({new.get('config')})" if new.get("config") else "")
            + f", {new.get('episodes')} episodes, fingerprint {new.get('fingerprint')}"
        )
    old_arch, new_arch = recorded.get("architecture") or {}, identity["architecture"]
    differ = [k for k in ARCHITECTURE_KEYS if k in old_arch and k in new_arch and old_arch[k] != new_arch[k]]
    if differ:
        problems.append(
            "its model differs in " + ", ".join(f"{k} ({old_arch[k]!r}, this run {new_arch[k]!r})" for k in differ)
        )
    if problems:
        raise ValueError(
            f"{where} holds another run: " + "; ".join(problems) + ". Resuming would mix the two (or fail on "
            f"the weights); {OVERWRITE_HINT}"
        )


# ------------------------------------------------------------------------------------------ checkpoints


def _checkpoint_step(path: Path) -> int | None:
    prefix = f"{PREFIX_CHECKPOINT_DIR}-"
    tail = path.name[len(prefix) :] if path.name.startswith(prefix) else ""
    return int(tail) if tail.isdigit() else None


def checkpoint_problem(path: str | os.PathLike) -> str | None:
    """What makes the checkpoint folder `path` unusable for a resume (a missing, empty or unreadable file), or
    None when it is complete: trainer_state.json and config.json parse, the safetensors header covers the file,
    and the optimizer / scheduler / RNG files that are there are whole zip archives (torch.save's format)."""
    from safetensors import safe_open

    path = Path(path)
    for name in ("trainer_state.json", "config.json"):
        f = path / name
        if not f.is_file():
            return f"no {name}"
        try:
            json.loads(f.read_text(encoding="utf-8"))
        except (json.JSONDecodeError, UnicodeDecodeError, OSError):
            return f"{name} is {'empty' if f.stat().st_size == 0 else 'not valid JSON'}"
    weights = sorted(path.glob("*.safetensors"))
    if not weights:
        return "no model.safetensors"
    for f in weights:
        try:
            with safe_open(str(f), framework="pt"):
                pass
        except Exception as exc:  # noqa: BLE001 - any reason the weights do not open makes the checkpoint unusable
            return f"{f.name} does not open ({exc})"
    for f in [*path.glob("*.pt"), *path.glob("*.pth"), *path.glob("*.bin")]:
        if not zipfile.is_zipfile(f):
            return f"{f.name} is truncated or not a torch file"
    return None


def last_complete_checkpoint(output_dir: str | os.PathLike) -> str | None:
    """The newest `checkpoint-N` folder in `output_dir` that is complete (`checkpoint_problem`), or None; every
    newer one it passes over is logged with its problem. Folders still being written (`.partial-*`) never count.
    """
    folder = Path(output_dir)
    if not folder.is_dir():
        return None
    found = sorted(
        ((step, p) for p in folder.iterdir() if p.is_dir() and (step := _checkpoint_step(p)) is not None),
        reverse=True,
    )
    for _, path in found:
        problem = checkpoint_problem(path)
        if problem is None:
            return str(path)
        logger.warning("skipping %s: %s (an interrupted save); resuming from an earlier checkpoint", path, problem)
    return None


def remove_partial_checkpoints(output_dir: str | os.PathLike) -> None:
    """Delete `.partial-*` folders: saves a crash interrupted (called under the folder's lock, before training)."""
    folder = Path(output_dir)
    if not folder.is_dir():
        return
    for p in folder.iterdir():
        if p.is_dir() and p.name.startswith(STAGING_PREFIX):
            logger.warning("removing %s: a checkpoint save that did not finish", p)
            shutil.rmtree(p, ignore_errors=True)


def remove_checkpoints(output_dir: str | os.PathLike) -> None:
    """Delete every `checkpoint-N` of an earlier run (`--overwrite_output_dir`): a later resume must never
    continue from a checkpoint of the run this one replaced."""
    folder = Path(output_dir)
    if not folder.is_dir():
        return
    for p in folder.iterdir():
        if p.is_dir() and _checkpoint_step(p) is not None:
            logger.info("--overwrite_output_dir: removing %s of the earlier run", p)
            shutil.rmtree(p)


__all__ = [
    "IDENTITY_FILE",
    "LOCK_FILE",
    "OutputDirInUse",
    "OutputDirLock",
    "architecture",
    "check_identity",
    "checkpoint_problem",
    "last_complete_checkpoint",
    "read_identity",
    "remove_checkpoints",
    "remove_partial_checkpoints",
    "run_identity",
    "write_identity",
]
