"""`reflow6d` command line: pack, train, evaluate, predict, export, demo (imported lazily: `--help` does not load
torch). Without click (the learner machine): `python -m reflow6d.learner` (train and evaluate)."""
from matting_render.cli import make_group

COMMANDS = {
    "pack": "reflow6d.commands:pack_cmd",
    "train": "reflow6d.commands:train_cmd",
    "evaluate": "reflow6d.commands:evaluate_cmd",
    "predict": "reflow6d.commands:predict_cmd",
    "export": "reflow6d.commands:export_cmd",
    "demo": "reflow6d.commands:demo_cmd",
    "configs": "reflow6d.commands:configs_cmd",
}

main = make_group(COMMANDS, "Train and evaluate ReFlow6D on BOP folders with refractive mattes.")

if __name__ == "__main__":
    main()
