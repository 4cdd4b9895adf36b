"""bench/ablation.py --report judges the paper's claims from the ledger alone: known answers on made-up ledgers."""
import importlib.util
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parent.parent


def load_ablation():
    spec = importlib.util.spec_from_file_location("ablation_bench", REPO / "bench" / "ablation.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def fake_run(variant, seed, ar_test, ar_shift, rng, n=200):
    splits = {}
    for split, ar in (("test", ar_test), ("test_shift", ar_shift)):
        # each target is right (AR 1) with probability ar; same keys on every run, as from the same test views
        hits = (rng.random(n) < ar).astype(float)
        targets = [{"key": f"{i}/0", "AR": h, "AR_VSD": h, "AR_MSSD": h, "AR_MSPD": h, "ADD(-S)": h,
                    "re_deg": 5.0, "te_mm": 3.0} for i, h in enumerate(hits)]
        summary = {"AR": hits.mean(), "AR_VSD": hits.mean(), "AR_MSSD": hits.mean(), "AR_MSPD": hits.mean(),
                   "ADD(-S) 0.1d": hits.mean(), "re_median_deg": 5.0, "te_median_mm": 3.0, "targets": n}
        splits[split] = {"summary": summary, "targets": targets}
    return {"variant": variant, "seed": seed, "splits": splits}


def claim(text: str, what: str, split: str) -> str:
    """The report's line for a claim on a split."""
    lines = [ln for ln in text.splitlines() if ln.startswith(f"- {what}") and f", {split}: " in ln]
    assert len(lines) == 1, text
    return lines[0]


def test_report_verdicts_follow_the_intervals(tmp_path):
    ablation = load_ablation()
    rng = np.random.default_rng(1)
    # full far above no_flow and geometric everywhere; no_composite the same as full; geometric collapses on the
    # shifted split while full barely moves; no_rho scored exactly as full (no difference at all)
    truth = {"full": (0.8, 0.75), "no_composite": (0.8, 0.75), "no_flow": (0.3, 0.3), "geometric": (0.6, 0.2)}
    runs = {f"{v}/seed{s}": fake_run(v, s, *truth[v], rng) for v in truth for s in (0, 1)}
    runs.update({f"no_rho/seed{s}": dict(runs[f"full/seed{s}"], variant="no_rho") for s in (0, 1)})
    text = ablation.report({"runs": runs}, tmp_path / "a.md", tmp_path / "a.png")
    flow = claim(text, "the refractive flow matters most", "test")
    assert flow.count(": holds") == 2, flow                      # AR and ADD(-S)
    assert claim(text, "the refractive intermediate beats", "test").count(": holds") == 2
    assert claim(text, "the compositing loss helps", "test_shift").count("cannot be decided") == 2
    assert claim(text, "rho adds little", "test").count(": holds (the interval lies within +-2.7)") == 2
    # no_composite and no_rho: equal in truth but drawn apart, so 200 targets cannot show them within 2.7 points
    assert claim(text, "rho alone adds little", "test").count("cannot be decided") == 2
    shift = next(line for line in text.splitlines() if "less hurt by a new environment" in line)
    assert shift.count(": holds") == 2 and shift.endswith(".")
    assert (tmp_path / "a.png").stat().st_size > 0 and (tmp_path / "a.md").read_text() == text


def test_seed_spread_widens_the_interval(tmp_path):
    """Two seeds that disagree (one run right on every target, one on none) leave the variant's mean at 0.5 but
    cannot be told from another variant at 0.4: the interval counts the seeds, not only the targets."""
    ablation = load_ablation()
    rng = np.random.default_rng(3)
    runs = {"full/seed0": fake_run("full", 0, 1.0, 1.0, rng), "full/seed1": fake_run("full", 1, 0.0, 0.0, rng),
            "geometric/seed0": fake_run("geometric", 0, 0.4, 0.4, rng),
            "geometric/seed1": fake_run("geometric", 1, 0.4, 0.4, rng)}
    text = ablation.report({"runs": runs}, tmp_path / "a.md", tmp_path / "a.png")
    assert claim(text, "the refractive intermediate beats", "test").count("cannot be decided") == 2


def test_report_the_opposite_is_named_and_mismatched_targets_refused(tmp_path, capsys):
    ablation = load_ablation()
    rng = np.random.default_rng(2)
    runs = {f"{v}/seed0": fake_run(v, 0, *ar, rng) for v, ar in
            {"full": (0.2, 0.2), "geometric": (0.7, 0.7)}.items()}
    text = ablation.report({"runs": runs}, tmp_path / "a.md", tmp_path / "a.png")
    assert all(claim(text, "the refractive intermediate", s).count("does not hold") == 2 for s in ablation.SPLITS)
    assert "Runs in the ledger: 2 (full 1, geometric 1)" in text and "another pack" not in text
    # a run trained on data rendered again (another pack hash) is named: its images are not the others'
    ledger = {"protocol": {"pack": "aaaa"}, "runs": dict(runs, **{"geometric/seed0": dict(runs["geometric/seed0"],
                                                                                        pack="bbbb")})}
    text = ablation.report(ledger, tmp_path / "a.md", tmp_path / "a.png")
    assert "Trained on another pack than the ledger's (aaaa): geometric/seed0 (pack bbbb)" in text
    runs["geometric/seed0"]["splits"]["test"]["targets"][0]["key"] = "999/0"
    with pytest.raises(SystemExit) as stop:
        ablation.report({"runs": runs}, tmp_path / "a.md", tmp_path / "a.png")
    assert stop.value.code == 2 and "was scored on other test targets" in capsys.readouterr().err


def test_a_pack_of_other_data_stops_the_study_instead_of_retraining_it(tmp_path, monkeypatch, capsys):
    """Data rendered again that differ from those the ledger's runs were trained on would make every finished run
    stale: the study stops with one line naming the pack, not hours of silent retraining."""
    ablation = load_ablation()
    pack = tmp_path / "train.npz"
    np.savez_compressed(pack, a=np.zeros(3))
    ledger = tmp_path / "ablation.json"
    ledger.write_text('{"protocol": {"pack": "0123456789abcdef"}, "runs": {"full/seed0": {}}}')
    monkeypatch.setattr(ablation, "prepare_data", lambda: pack)
    monkeypatch.setattr(ablation, "LEDGER", ledger)
    monkeypatch.setattr("sys.argv", ["ablation.py"])
    with pytest.raises(SystemExit) as stop:
        ablation.main()
    err = capsys.readouterr().err
    assert stop.value.code == 2 and err.startswith(f"error: {pack}: its hash ") and err.count("\n") == 1
    assert "is not the ledger's 0123456789abcdef" in err
    # a run that is not in the study is refused before anything is rendered, not silently skipped
    monkeypatch.setattr("sys.argv", ["ablation.py", "--only", "full/seed7"])
    monkeypatch.setattr(ablation, "prepare_data", lambda: pytest.fail("rendered for a run not in the study"))
    with pytest.raises(SystemExit) as stop:
        ablation.main()
    err = capsys.readouterr().err
    assert stop.value.code == 2
    assert err.startswith("error: --only full/seed7: not a run of the study (one of full/seed0")
    # the same arrays packed again years later give the same file: the ledger's hash comes back
    monkeypatch.setattr("time.time", lambda: 2.0e9)
    np.savez_compressed(tmp_path / "again.npz", a=np.zeros(3))
    assert ablation.file_hash(tmp_path / "again.npz") == ablation.file_hash(pack)
