"""benchmarks/table_state.py carries an unfinished row of the full-budget table across sessions:
one file with the row's resume point and its best step, restored byte for byte, refused while a
finished row is unscored, removed once nothing is left to carry."""

from __future__ import annotations

import json
import subprocess
import sys
import tarfile

from conftest import CYPRUS_23, REPO, needs_data

SCRIPT = REPO / "benchmarks" / "table_state.py"


def _state(*args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(SCRIPT), *map(str, args)], capture_output=True, text=True,
                          cwd=REPO, timeout=120)


@needs_data
def test_save_restore_resume_and_done(tmp_path):
    from keydance.model import build_config
    from keydance.train import train

    cfg = tmp_path / "cfg.json"
    cfg.write_text(json.dumps({"train": {"batches_per_epoch": 1, "batch_size": 4, "steps": 3, "val_every": 1,
                                         "val_lengths": [5], "val_max_windows": 4}}))
    runs, docs, tar = tmp_path / "runs", tmp_path / "docs", tmp_path / "resume" / "table-full.tar"
    opts = ["--docs", docs, "--tar", tar]
    train(build_config("cpu", str(cfg)), [str(CYPRUS_23)], str(runs / "whole"), max_steps=2, progress=False)
    st = _state("status", runs, *opts)
    assert st.returncode == 0 and "whole: at step 2" in st.stdout and "one_lstm: not started" in st.stdout

    saved = _state("save", runs, *opts)
    assert saved.returncode == 0, saved.stderr
    with tarfile.open(tar) as t:
        assert sorted(t.getnames()) == ["whole/checkpoint-best.pt", "whole/checkpoint-last.pt",
                                        "whole/config.json", "whole/metrics.jsonl"]

    moved = tmp_path / "next-session"
    assert _state("restore", moved, *opts).returncode == 0
    last = (runs / "whole" / "checkpoint-last.pt").read_bytes()
    assert (moved / "whole" / "checkpoint-last.pt").read_bytes() == last  # the resume point is exact
    again = _state("restore", moved, *opts)
    assert again.returncode == 0 and "already there; kept" in again.stdout

    train(build_config("cpu", str(cfg)), [str(CYPRUS_23)], str(moved / "whole"), resume=True, progress=False)
    assert "whole: finished at step 3" in _state("status", moved, *opts).stdout
    refused = _state("save", moved, *opts)
    assert refused.returncode == 2 and "not scored" in refused.stderr and tar.is_file()

    (docs / "rows" / "whole").mkdir(parents=True)
    (docs / "rows" / "whole" / "results.json").write_text("{}")
    assert "whole: done" in _state("status", moved, *opts).stdout
    cleared = _state("save", moved, *opts)
    assert cleared.returncode == 0 and not tar.exists()
