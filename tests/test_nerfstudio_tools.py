"""nerfstudio's own tools on an `ulfloc` run, as a user calls them: no environment variable needed."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

BIN = Path(sys.executable).parent


def _run(tool: str, *args: str) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != "TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD"}
    proc = subprocess.run([str(BIN / tool), *args], capture_output=True, text=True, timeout=600, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc


def test_ns_eval_scores_the_map(trained, tmp_path):
    _, config_path, _ = trained
    _run("ns-eval", "--load-config", str(config_path), "--output-path", str(tmp_path / "eval.json"))
    results = json.loads((tmp_path / "eval.json").read_text())["results"]
    assert results["psnr"] > 20.0 and 0 < results["ssim"] <= 1


def test_ns_export_gaussian_splat_writes_the_splats(trained, tmp_path):
    trainer, config_path, _ = trained
    _run("ns-export", "gaussian-splat", "--load-config", str(config_path), "--output-dir", str(tmp_path))
    header = (tmp_path / "splat.ply").read_bytes().split(b"end_header")[0].decode()
    count = int(next(ln.split()[-1] for ln in header.splitlines() if ln.startswith("element vertex")))
    opacities = trainer.pipeline.model.opacities.detach().cpu().numpy().ravel()
    # ns-export drops the Gaussians below 1/255 opacity and keeps every other one.
    assert count == int(np.sum(opacities >= -5.5373)), header  # logit(1/255), as ns-export
