"""A training run's folder: opening it (fresh or resumed), its lock (one run per folder),
config.json and metrics.jsonl, and the description of the machine that ran it."""

from __future__ import annotations

import json
import os
import platform
from pathlib import Path

from keydance.checkpoint import load_checkpoint
from keydance.errors import KeydanceError, atomic_write
from keydance.model.config import retired_settings
from keydance.training.distributed import Distributed


def machine() -> str:
    """CPU, core count and torch version, for the checkpoint's record."""
    import torch

    return f"{platform.machine()} {platform.processor() or ''} {os.cpu_count()} cores, torch {torch.__version__}".strip()


def hold_run_lock(run: Path):
    """Hold RUN/.lock for as long as this process lives (an fcntl lock, so a killed run leaves
    nothing that blocks the next); a second run on the same folder stops at once, naming the
    process that holds it. Returns the open lock file (keep it referenced)."""
    import fcntl
    import socket

    fh = open(run / ".lock", "a+")  # noqa: SIM115  (held open: the lock lasts as long as the file)
    try:
        fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        fh.seek(0)
        holder = fh.read().strip() or "another process"
        fh.close()
        raise KeydanceError(f"another training run holds this run folder ({holder}); wait for it or stop it", run) from None
    fh.seek(0)
    fh.truncate()
    fh.write(f"pid {os.getpid()} on {socket.gethostname()}\n")
    fh.flush()
    return fh


def start_run_logs(run: Path, cfg, resumed_at: int | None) -> None:
    """Write RUN/config.json; on resume (at step ``resumed_at``), drop the RUN/metrics.jsonl
    records of the steps after the checkpoint (they are replayed) and any line a kill cut."""
    metrics_log = run / "metrics.jsonl"
    with atomic_write(run / "config.json", "w") as fh:
        fh.write(json.dumps(cfg.to_dict(), indent=1))
    if resumed_at is not None and metrics_log.is_file():
        keep = []
        for line in metrics_log.read_text().splitlines():
            try:
                if json.loads(line)["step"] <= resumed_at:
                    keep.append(line)
            except (ValueError, KeyError):
                pass
        with atomic_write(metrics_log, "w") as fh:
            fh.write("".join(x + "\n" for x in keep))


def open_run(out: str, resume: bool, dist: Distributed):
    """(run folder, its lock or None, the checkpoint to resume or None). Rank 0 makes the folder,
    holds its lock and clears half-written temporaries; a fresh run refuses a used folder."""
    run = Path(out)
    lock = None
    if dist.main:
        from keydance.outputs import check_new_folder

        if run.exists() and not run.is_dir():
            raise KeydanceError("--out names an existing file; a run is a folder (choose a new name)", run)
        check_new_folder(run)  # its nearest existing folder can be written: nothing is made before
        try:
            run.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            raise KeydanceError(f"cannot make the run folder ({err.strerror or err})", run) from None
        lock = hold_run_lock(run)
        for stale in run.glob(".checkpoint-*.pt.*.tmp"):  # half-written by a killed run
            stale.unlink(missing_ok=True)
    last_path = run / "checkpoint-last.pt"
    if resume:
        if not last_path.is_file():
            raise KeydanceError("--resume: no checkpoint-last.pt to resume from", run)
        ck = load_checkpoint(last_path)
        retired = retired_settings(ck["config"])
        if retired:
            raise KeydanceError(f"--resume: this run was trained with {', '.join(retired)}, which this keydance "
                                "no longer has, so the resume would not be exact", last_path)
        return run, lock, ck
    if last_path.exists() and dist.main:
        raise KeydanceError("run folder already has a checkpoint; pass --resume or choose a new --out", run)
    return run, lock, None
