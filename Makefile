# handd: two commands do everything on a fresh machine: `make demo` and `make test`.
#
# What each installs into .venv (scripts/setup.sh): `make demo` the runtime only (what the device gets);
# `make test`, `make lint` and `make model` the runtime + dev + train extras (TensorFlow and the synthesizers,
# about 1.7 GB: the training tests need them, and CI runs `make test`, so CI runs them); `make bench` + bench.
VENV := .venv
BIN := $(VENV)/bin
RUNTIME_STAMP := $(VENV)/.setup-runtime
STAMP := $(VENV)/.setup-done
BENCH_STAMP := $(VENV)/.bench-done

.PHONY: setup demo test test-aarch64 lint check format bench report model install uninstall clean faults soak

setup: $(STAMP)

$(RUNTIME_STAMP): pyproject.toml scripts/setup.sh
	HANDD_EXTRAS= bash scripts/setup.sh
	touch $@

$(STAMP): pyproject.toml scripts/setup.sh
	HANDD_EXTRAS=train,dev bash scripts/setup.sh
	touch $@ $(RUNTIME_STAMP)

$(BENCH_STAMP): $(STAMP)
	HANDD_EXTRAS=train,dev,bench bash scripts/setup.sh
	touch $@

demo: $(RUNTIME_STAMP)
	bash scripts/demo.sh

test: $(STAMP)
	$(BIN)/pytest -q

# handd on arm64 (emulated Debian 12 root, cached outside the repository; as root): scripts/test-aarch64.sh.
# AARCH64=smoke: install + classify + a short replay only. Times in README.md, "aarch64".
AARCH64 ?= full
test-aarch64: $(STAMP)
	bash scripts/test-aarch64.sh $(AARCH64)

lint: $(STAMP)
	$(BIN)/ruff format --check handd tests bench scripts
	$(BIN)/ruff check handd tests bench scripts
	$(BIN)/mypy handd
	$(BIN)/lint-imports

check: lint test

format: $(STAMP)
	$(BIN)/ruff format handd tests bench scripts
	$(BIN)/ruff check --fix handd tests bench scripts

# The fault campaign of issue 13 (docs/RELIABILITY.md): every probe, a table, bench/results/faults.json.
# SOAK_HOURS of replayed speech and noise end it (0.05 h here; `make soak` runs the 24-hour one).
FLOOD_S ?= 10
SOAK_HOURS ?= 0.05
faults: $(STAMP)
	$(BIN)/python -m bench.faults --flood-s $(FLOOD_S) --soak-hours $(SOAK_HOURS)

HOURS ?= 24
soak: $(STAMP)
	nice -n 10 $(BIN)/python -m bench.soak --hours $(HOURS) --out bench/results/soak-$(HOURS)h.json

bench: $(BENCH_STAMP)
	$(BIN)/python -m bench.run

report: $(BENCH_STAMP)
	$(BIN)/python -m bench.report

# Retrains the shipped models from ../shared/data/speech (or DATA=...) and writes models/*.tflite + .json,
# then the enrollment calibration banks of the models enrollment runs on (tied to each model's sha256).
# CACHE=~/.cache/handd reuses features computed elsewhere (the encoder's take 35 minutes from nothing).
DATA ?= ../shared/data/speech
CACHE ?= cache
model: $(STAMP)
	@start=$$(date +%s); \
	$(BIN)/handd train $(DATA) --arch whisper --out models/whisper.tflite --cache $(CACHE) && \
	echo "make model: whisper in $$(( ($$(date +%s) - start) / 60 )) min" && \
	$(BIN)/handd train $(DATA) --arch paper --out models/paper.tflite --cache $(CACHE) && \
	$(BIN)/handd train $(DATA) --arch kws --out models/kws.tflite --cache $(CACHE) && \
	for m in whisper kws; do \
		$(BIN)/handd eval enroll $(DATA) --model models/$$m.tflite --voice model --voice ge2e \
			--write-bank models/$$m.bank.npz --out runs/enroll-$$m || exit 1; \
	done && \
	echo "make model: all three models rebuilt in $$(( ($$(date +%s) - start) / 60 )) min"

install:
	bash scripts/install.sh install

uninstall:
	bash scripts/install.sh uninstall

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache .mypy_cache .ruff_cache
