# Two commands do all the setup on a fresh Debian/Ubuntu machine:
#   make demo   simulate a session and print what it holds
#   make test   lint, type-check and run the whole test suite (starts JACK itself)
PY      ?= python3
VENV    ?= .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed
SYSPKGS := libportaudio2 libsndfile1 jackd2 libegl1 libgl1 libxkbcommon0 libfontconfig1 libdbus-1-3 libglib2.0-0

.PHONY: demo test sysdeps venv lint bench clean

$(STAMP): pyproject.toml
	@bash scripts/sysdeps.sh $(SYSPKGS)
	$(PY) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet --disable-pip-version-check -e '.[gui,dev]'
	@touch $(STAMP)

venv: $(STAMP)

sysdeps:
	@bash scripts/sysdeps.sh $(SYSPKGS)

demo: $(STAMP)
	@bash scripts/demo.sh $(BIN)

test: $(STAMP)
	@bash scripts/run-tests.sh $(BIN)

lint: $(STAMP)
	$(BIN)/ruff check emacap tests benchmarks
	$(BIN)/mypy

bench: $(STAMP)
	$(BIN)/python -m benchmarks

clean:
	rm -rf $(VENV) build *.egg-info demo-session
