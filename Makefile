# The two set-up commands of the README:
#   make demo   set up (Debian packages, .venv, phongfit[all]) and run `phongfit demo`
#   make test   the same set-up, the linter, the documentation site built with
#               --strict, then the whole test suite (what CI runs)
# and, for the edit loop and the docs:
#   make test-fast   the tests that are not slow and need neither OpenGL nor Mitsuba
#   make lint        ruff alone, from its own small .venv-lint (ruff pinned by
#                    constraints.txt: no JAX, no phongfit install)
#   make docs        serve the documentation site (mkdocs serve, http://127.0.0.1:8000)
.PHONY: setup demo test test-fast lint bench docs

# mkdocs-material's banner about its successor, printed on every build. (The
# docs build below must not take --quiet instead: it hides the warnings that
# --strict turns into a failure; tests/test_docs.py checks this line.)
export NO_MKDOCS_2_WARNING := 1

setup:
	@bash scripts/setup.sh

demo: setup
	.venv/bin/phongfit demo

# The optional backends are installed by the set-up, so here a missing OpenGL
# context or Mitsuba fails the suite instead of skipping it.
test: setup lint
	.venv/bin/mkdocs build --strict --site-dir site
	PHONGFIT_REQUIRE_GL=1 PHONGFIT_REQUIRE_MITSUBA=1 PHONGFIT_REQUIRE_DASK=1 .venv/bin/python -m pytest -q -n 2 --durations=15

test-fast: setup
	.venv/bin/python -m pytest -q -n 2 -m "not slow and not gl and not mitsuba"

lint:
	@bash scripts/setup.sh lint
	.venv-lint/bin/ruff check phongfit tests experiments _phongfit_pytestplugin.py

bench: setup
	.venv/bin/python experiments/bench_render.py

docs: setup
	.venv/bin/mkdocs serve
