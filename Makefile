# The two entry points of the README. Both create and reuse .venv (scripts/setup-venv.sh).
.PHONY: demo test venv image-check stack-check

venv:
	@./scripts/setup-venv.sh

demo: venv
	.venv/bin/forethought demo

test: venv
	.venv/bin/ruff check service client tests examples scripts
	.venv/bin/mypy
	.venv/bin/lint-imports
	.venv/bin/pytest

# The container image and the compose stack, built and run with podman (docs/deploy.md); root, apt.
image-check: venv
	nice -n 10 .venv/bin/python scripts/image_check.py

stack-check: venv
	nice -n 10 .venv/bin/python scripts/stack_check.py
