"""The installed package works outside the checkout (issue 28, section 1): build the wheel, install it with
--no-deps into a fresh venv that sees this venv's dependencies through a .pth, and from a folder outside the
checkout render a 1-view demo dataset, pack it and train 2 iterations through the console scripts."""
import os
import site
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent

pytestmark = [pytest.mark.slow, pytest.mark.blender]


def run(cmd, cwd, env, timeout=600):
    r = subprocess.run([str(c) for c in cmd], cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    assert r.returncode == 0, f"{cmd}\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}"
    return r.stdout


def test_wheel_renders_packs_and_trains_outside_the_checkout(tmp_path):
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    env["TQDM_DISABLE"] = "1"
    # the wheel from the sources (no isolation: no index needed; setuptools is this venv's)
    run([sys.executable, "-m", "build", "--wheel", "--no-isolation", "--outdir", tmp_path / "dist", REPO],
        tmp_path, env)
    wheel = next((tmp_path / "dist").glob("reflow6d_toolkit-*.whl"))
    venv = tmp_path / "venv"
    run([sys.executable, "-m", "venv", "--without-pip", venv], tmp_path, env)
    vpy = venv / "bin" / "python"
    purelib = run([vpy, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"], tmp_path, env).strip()
    deps = site.getsitepackages()[0] if site.getsitepackages() else sysconfig.get_paths()["purelib"]
    Path(purelib, "lock_venv.pth").write_text(deps + "\n")   # the dependencies, after the wheel's own files
    run([sys.executable, "-m", "pip", "--python", vpy, "install", "-q", "--no-deps", wheel], tmp_path, env)

    work = tmp_path / "elsewhere"
    work.mkdir()
    where = run([vpy, "-c", "import matting_render; print(matting_render.__file__)"], work, env)
    assert not where.startswith(str(REPO)), where          # the installed copy, not the checkout
    bin_ = venv / "bin"
    assert run([bin_ / "matting-render", "--version"], work, env).split()[-1] == \
        run([bin_ / "reflow6d", "--version"], work, env).split()[-1]
    cam = [a for kv in ("width=80", "height=60", "fx=75.0", "fy=75.0", "cx=39.5", "cy=29.5")
           for a in ("--set", f"camera.{kv}")]
    run([bin_ / "matting-render", "render", "--config", "demo", "--out", "ds", "--views", "1", "--workers", "1",
         *cam, "--set", "render.rho_samples=16", "--set", "render.rgb_samples=2", "--quiet"], work, env)
    assert any((work / "ds" / "train_pbr").rglob("flow/*.exr"))
    run([bin_ / "reflow6d", "pack", "ds", "--out", "ds.npz", "--config", "reflow6d_cpu"], work, env)
    run([bin_ / "reflow6d", "train", "--data", "ds.npz", "--config", "reflow6d_cpu", "--iterations", "2",
         "--batch-size", "1", "--out", "run", "--quiet"], work, env)      # one training view
    assert (work / "run" / "last.pt").is_file()
