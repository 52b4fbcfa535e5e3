# make demo: venv + install + train the built-in scene, then write renders and metrics under demo/.
# make test: venv + install + the test suite (CI runs this).
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-stamp
DEMO_OUT ?= demo/run

.PHONY: demo test test-fast install clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	# The CPU build of torch on these machines; an unpinned torch would pull a multi-GB CUDA build.
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -e '.[test,viz,viewer]'
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	rm -rf $(DEMO_OUT)
	$(VENV)/bin/gridnerf train --config configs/demo.toml --out $(DEMO_OUT)
	$(VENV)/bin/gridnerf render $(DEMO_OUT) --split test
	@$(PY) -c "import json; m = json.load(open('$(DEMO_OUT)/metrics.json')); print(f\"demo: test PSNR {m['psnr']:.2f} dB, SSIM {m['ssim']:.3f}, {m['steps']} steps in {m['train_seconds']:.1f} s -> $(DEMO_OUT)\")"

test: $(STAMP)
	$(PY) -m pytest -q

test-fast: $(STAMP)
	$(PY) -m pytest -q -m "not slow"

clean:
	rm -rf $(VENV) demo
