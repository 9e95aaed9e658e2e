# Two commands do all the setup on a fresh Debian/Ubuntu machine:
#   make demo   simulate a session and print what it holds
#   make test   lint, type-check and run the whole test suite (starts JACK itself)
# Python packages come from requirements.lock, the versions the suite was tested
# with; `make lock` re-resolves it from pyproject.toml (uv pip compile).
PY      ?= python3
VENV    ?= .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed
LOCK    := requirements.lock
PIP_PIN := pip==26.3.1
UV_PIN  := uv==0.13.15
SYSPKGS := libportaudio2 libsndfile1 libusb-1.0-0 jackd2 libegl1 libgl1 libxkbcommon0 libfontconfig1 libdbus-1-3 libglib2.0-0 xvfb xauth xdotool libxcb-icccm4 libxcb-keysyms1 libxcb-cursor0 libxcb-image0 libxcb-render-util0 libxcb-shape0 libxcb-xinerama0 libxcb-randr0 libxcb-xfixes0 libxkbcommon-x11-0

.PHONY: demo test sysdeps venv lint bench lock clean bids-validator

$(STAMP): pyproject.toml $(LOCK)
	@bash scripts/sysdeps.sh $(SYSPKGS)
	$(PY) -m venv $(VENV)
	$(BIN)/pip install --quiet --disable-pip-version-check '$(PIP_PIN)'
	$(BIN)/pip install --quiet --disable-pip-version-check -c $(LOCK) -e '.[gui,dask,hf,dev]'
	@touch $(STAMP)

# Re-resolve every Python package of the gui, dask, hf and dev extras, for Python 3.10 and
# newer, into requirements.lock. Commit the result after `make test` passes on it.
lock: $(STAMP)
	$(BIN)/pip install --quiet --disable-pip-version-check '$(UV_PIN)'
	$(BIN)/uv pip compile pyproject.toml --extra gui --extra dask --extra hf --extra dev --universal \
	    --python-version 3.10 --upgrade -o $(LOCK)

venv: $(STAMP)

sysdeps:
	@bash scripts/sysdeps.sh $(SYSPKGS)

demo: $(STAMP)
	@bash scripts/demo.sh $(BIN)

test: $(STAMP)
	@bash scripts/run-tests.sh $(BIN)

# The official BIDS validator (npm, on the system's Node.js) in ~/.cache/emacap; make test runs it.
bids-validator:
	@bash scripts/bids-validator.sh

lint: $(STAMP)
	$(BIN)/ruff check emacap tests benchmarks
	$(BIN)/mypy

bench: $(STAMP)
	$(BIN)/python -m benchmarks

clean:
	rm -rf $(VENV) build *.egg-info demo-session
