"""Progress bars (matting_render.progress): off with --quiet (enabled=False) and with TQDM_DISABLE=1, for every
long command of both packages (render, annotate, crosscheck, train, evaluate, pack go through it)."""
import os
import subprocess
import sys

from matting_render.dataset.work import run_chunks
from matting_render.progress import bar


def test_a_bar_shows_unless_turned_off(capsys):
    list(bar(range(3), desc="on"))
    assert "on" in capsys.readouterr().err
    list(bar(range(3), desc="off", enabled=False))
    assert capsys.readouterr().err == ""


def test_tqdm_disable_turns_every_bar_off():
    code = ("from matting_render.progress import bar; from matting_render.dataset.work import run_chunks; "
            "list(bar(range(3), desc='x')); run_chunks(lambda c: None, [[1], [2]], 1, 'chunks', 'img')")
    for env, shown in (({}, True), ({"TQDM_DISABLE": "1"}, False)):
        r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                           env={**os.environ, **env})
        assert ("x:" in r.stderr and "chunks:" in r.stderr) == shown and (shown or r.stderr == ""), r.stderr


def test_run_chunks_is_silent_when_quiet(capsys):
    done = []
    run_chunks(done.append, [[1], [2], [3]], 2, "render", "img", progress=False)
    assert sorted(map(tuple, done)) == [(1,), (2,), (3,)] and capsys.readouterr().err == ""
