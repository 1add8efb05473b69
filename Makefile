# The two entry points of the README. Both create and reuse .venv (scripts/setup-venv.sh).
.PHONY: demo test venv

venv:
	@./scripts/setup-venv.sh

demo: venv
	.venv/bin/forethought demo

test: venv
	.venv/bin/ruff check service client tests examples scripts
	.venv/bin/mypy
	.venv/bin/lint-imports
	.venv/bin/pytest
