# probebake: the two commands a newcomer needs are `make serve` and `make test`.
PY      ?= python3
VENV    := .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed
WEB_STAMP := node_modules/.probebake-vendored
HOST    ?= 127.0.0.1
PORT    ?= 8000
export PROBEBAKE_SCENES ?= $(abspath ../shared/scenes)

.PHONY: setup system-deps web-deps browser-deps serve test test-browser lint bench bench-quick bench-deps clean

# Mesa's EGL + llvmpipe (software OpenGL 4.5): installed when missing and we are root.
system-deps:
	@if ! ldconfig -p | grep -q 'libEGL_mesa.so' ; then \
	  if [ "$$(id -u)" = "0" ]; then \
	    echo "installing Mesa EGL (llvmpipe)"; \
	    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq \
	      libegl1 libegl-mesa0 libgl1-mesa-dri libgles2 libglvnd0 >/dev/null; \
	  else \
	    echo "Mesa EGL missing: run 'sudo apt-get install libegl1 libegl-mesa0 libgl1-mesa-dri'"; exit 1; \
	  fi; \
	fi

$(STAMP): pyproject.toml
	@$(MAKE) --no-print-directory system-deps
	@test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[dev]'
	@touch $(STAMP)

# the web page's pinned npm packages (package.json + package-lock.json: three, swagger-ui-dist, redoc,
# and for the tests playwright-core, gltf-validator, ktx-parse), vendored into service/static/vendor
$(WEB_STAMP): package.json package-lock.json renderer/exports/LightProbeGridLoader.js service/webassets.py | $(STAMP)
	@if ! command -v npm >/dev/null 2>&1 && [ "$$(id -u)" = "0" ]; then \
	  echo "installing Node.js and npm"; \
	  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq nodejs npm >/dev/null; \
	fi
	@if command -v npm >/dev/null 2>&1; then \
	  npm ci --ignore-scripts --no-audit --no-fund --loglevel=error && $(BIN)/python -m service.webassets && touch $(WEB_STAMP); \
	else \
	  echo "npm missing: the viewer, /docs and /redoc need Node.js 18+ and npm ('sudo apt-get install nodejs npm')"; \
	fi

web-deps: $(WEB_STAMP)

# Debian's chromium for the browser tests (driven by playwright-core; no browser is downloaded)
browser-deps:
	@if [ ! -x /usr/bin/chromium ]; then \
	  if [ "$$(id -u)" = "0" ]; then \
	    echo "installing chromium (browser tests)"; \
	    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null; \
	  else \
	    echo "chromium missing: the browser tests will skip ('sudo apt-get install chromium')"; \
	  fi; \
	fi

setup: $(STAMP) $(WEB_STAMP)

serve: $(STAMP) $(WEB_STAMP)
	$(BIN)/probebake serve --host $(HOST) --port $(PORT)

# ruff on everything; mypy on renderer/ and service/ (pyproject.toml's [tool.mypy]: zero errors)
lint: $(STAMP)
	$(BIN)/ruff check renderer service tests bench
	$(BIN)/mypy

test: $(STAMP) $(WEB_STAMP) browser-deps lint
	$(BIN)/python -m pytest -q

# the browser tests alone (tests/test_browser.py): upload, volumes, bake, viewer, downloads, /docs
test-browser: $(STAMP) $(WEB_STAMP) browser-deps
	$(BIN)/python -m pytest -q tests/test_browser.py tests/test_exports.py

bench-deps: $(STAMP)
	$(BIN)/pip install -q -e '.[bench]'
	sh bench/install_deps.sh

# under 5 minutes: reduced sweeps, bench/results/quick.json
bench-quick: bench-deps
	$(BIN)/python -m bench.run --quick

# everything: time-vs-error sweeps and charts, the 512-probe scaling run, leaks, preview volumes,
# Sponza against the reference (bench/results/large_scene.json, large_scene_1m.json: ~1 m interior lattice), scale / offset stability (stability.json)
bench: bench-deps web-deps browser-deps
	$(BIN)/python -m bench.run
	$(BIN)/python -m bench.scaling
	$(BIN)/python -m bench.leak
	$(BIN)/python -m bench.preview_volumes
	$(BIN)/python -m bench.preview_error
	$(BIN)/python -m bench.rays
	$(BIN)/python -m bench.large_scene
	$(BIN)/python -m bench.large_scene --spacing 1
	$(BIN)/python -m bench.receivers
	$(BIN)/python -m bench.auto_budget
	$(BIN)/python -m bench.stability
	$(BIN)/python -m bench.viewer_exports
	$(BIN)/python -m bench.memory_estimate
	$(BIN)/python -m bench.load
	$(BIN)/python -m bench.target_error
	$(BIN)/python -m bench.hardening
	$(BIN)/python -m bench.sky
	$(BIN)/python -m bench.presets
	$(BIN)/python -m bench.capture
	$(BIN)/python -m bench.capture_aa
	$(BIN)/python -m bench.relight
	$(BIN)/python -m bench.farm
	$(BIN)/python -m bench.readme_tables

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache node_modules service/static/vendor
