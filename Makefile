# The README's entry points. Every target bootstraps the workspace first (idempotent, seconds
# when nothing changed). Extra arguments: make demo ARGS="--steps 50 --controller dlqr".
SHELL := /bin/bash
.PHONY: bootstrap demo test lint bench

bootstrap:
	@ros2_ws/bootstrap

demo: bootstrap
	@source ros2_ws/env.sh && slip demo $(ARGS)

test: bootstrap
	@source ros2_ws/env.sh && ruff check . && lint-imports && python -m pytest $(ARGS)

lint: bootstrap
	@source ros2_ws/env.sh && ruff check . && lint-imports

bench: bootstrap
	@source ros2_ws/env.sh && slip bench $(ARGS)
