"""Markers for the expensive parts of the suite, so that `pytest -m "not blender and not mitsuba"` (make
test-fast) is a quick loop: `blender` (real Blender renders), `mitsuba` (real Mitsuba renders), `slow`;
`cluster` (a real local SLURM: make test-cluster, left out of make test).

A test without the `blender` marker that starts Blender in this process, or one without `mitsuba` that renders
with Mitsuba, fails: the markers stay true."""
import pytest

MARKERS = {
    "blender": "runs real Blender (bpy) renders",
    "mitsuba": "runs real Mitsuba 3 renders",
    "slow": "takes more than a few seconds (training, large renders)",
    "cluster": "submits jobs to a real local SLURM (make test-cluster; make test leaves it out)",
}
GUARDED = {  # marker -> (module, function) that does the expensive work in this process
    "blender": [("matting_render.render.jobs", "run_blender_script")],
    "mitsuba": [("matting_render.crosscheck.mitsuba_render", "trace_refraction"),
                ("matting_render.crosscheck.mitsuba_render", "render_rho"),
                ("matting_render.crosscheck.compare", "trace_refraction"),
                ("matting_render.crosscheck.compare", "render_rho")],
}


def pytest_configure(config):
    for name, text in MARKERS.items():
        config.addinivalue_line("markers", f"{name}: {text}")


@pytest.fixture(autouse=True)
def _unmarked_expensive_work_fails(request, monkeypatch):
    import importlib

    # import every module before patching any, so that no module binds a patched function at its import
    modules = {m: importlib.import_module(m) for targets in GUARDED.values() for m, _ in targets}
    for marker, targets in GUARDED.items():
        if request.node.get_closest_marker(marker):
            continue
        for module, name in targets:
            def refuse(*args, _m=marker, _n=name, **kwargs):
                raise AssertionError(f"{request.node.nodeid} calls {_n} but is not marked @pytest.mark.{_m}")
            monkeypatch.setattr(modules[module], name, refuse)
