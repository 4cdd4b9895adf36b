# One entry point for users and CI. `make setup` is idempotent: a no-op once .venv matches requirements.txt.
PY      := .venv/bin/python
STAMP   := .venv/.setup-stamp
DATASET ?= demo
OUT     ?= data/$(DATASET)
VIEWS   ?=
WORKERS ?= 2
DEVICE  ?= auto
MODELS_DIR ?=
OBJ     ?=
BOP     ?=
SPLIT   ?=
RUN     ?= runs/$(DATASET)
APT_LIBS := libx11-6 libxrender1 libxfixes3 libxi6 libxkbcommon0 libsm6 libgl1 libxxf86vm1 libegl1 libglib2.0-0

.PHONY: setup setup-dev test test-cluster lint test-fast demo render annotate train eval crosscheck bench ablation clean

setup: $(STAMP)

$(STAMP): requirements.txt pyproject.toml scripts/setup_system.sh
	bash scripts/setup_system.sh
	test -x $(PY) || python3.11 -m venv .venv
	$(PY) -m pip install -q --disable-pip-version-check -r requirements.txt
	$(PY) -m pip install -q --disable-pip-version-check --no-deps --no-build-isolation -e .
	$(PY) -c "import bpy, mitsuba, torch, cv2, OpenEXR, trimesh; print('setup ok: bpy', bpy.app.version_string, 'torch', torch.__version__)"
	touch $(STAMP)

# dev dependencies for studies (bench/ablation.py), not needed by the tests
setup-dev: setup
	$(PY) -m pip install -q --disable-pip-version-check -r requirements-dev.txt "numpy==1.26.4"

LIBRARY := matting_render reflow6d blender_scripts

test: setup lint
	$(PY) -m pytest -q -m "not cluster" tests

# the SLURM job scripts on a real one-node SLURM on localhost (scripts/slurm/local_cluster.sh; root, apt)
test-cluster: setup
	$(PY) -m pytest -q -m cluster tests

# ruff: mistakes and dead code; pylint's similarity check: no concept written twice (5+ repeated lines)
lint: setup
	$(PY) -m ruff check $(LIBRARY) tests bench
	$(PY) -m pylint --disable=all --enable=duplicate-code --min-similarity-lines=5 --score=n $(LIBRARY)

# the quick loop while editing: no real Blender or Mitsuba renders
test-fast: setup
	$(PY) -m pytest -q -m "not blender and not mitsuba" tests

demo: setup
	$(PY) -m reflow6d.demo --out demo_out --report demo_report

render: setup
	$(PY) -m matting_render.cli render --config configs/$(DATASET).yaml --out $(OUT) --workers $(WORKERS) --device $(DEVICE) $(if $(VIEWS),--views $(VIEWS)) $(if $(MODELS_DIR),--models-dir $(MODELS_DIR)) --resume

# mattes for the GT poses of an existing BOP dataset: make annotate BOP=data/tod SPLIT=test [WORKERS=4]
annotate: setup
	$(if $(BOP),,$(error give BOP=DATASET_FOLDER))$(if $(SPLIT),,$(error give SPLIT=NAME))
	$(PY) -m matting_render.cli annotate $(BOP) --split $(SPLIT) --workers $(WORKERS) --device $(DEVICE) $(if $(MODELS_DIR),--models-dir $(MODELS_DIR)) --resume

crosscheck: setup
	$(PY) -m matting_render.cli crosscheck $(OUT) --report $(OUT)/crosscheck.json

train: setup
	$(PY) -m reflow6d.cli train --data $(OUT) $(if $(OBJ),--obj $(OBJ)) --config configs/train/reflow6d.yaml --out $(RUN)

eval: setup
	$(PY) -m reflow6d.cli evaluate --data $(OUT) --split test --checkpoint $(RUN)/last.pt --out $(RUN)/eval

# every speed benchmark (about 30 minutes on 2 cores), then issue 13's targets in one table (bench/summary.py);
# bench/accuracy.py needs a trained checkpoint and runs on its own (docs/ACCURACY.md)
bench: setup
	$(PY) bench/render_matte.py
	$(PY) bench/render_dataset.py
	$(PY) bench/decode_speed.py
	$(PY) bench/decode_noise.py
	$(PY) bench/infer_speed.py
	$(PY) bench/train_speed.py
	$(PY) bench/summary.py

# the powered ablation study (issue 15): resumable, hours on the CPU; `make ablation REPORT=1` tabulates the ledger
ablation: setup-dev
	$(PY) bench/ablation.py $(if $(REPORT),--report)

clean:
	rm -rf demo_out demo_report .pytest_cache
