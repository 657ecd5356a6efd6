# The README's entry points. Every target bootstraps the workspace first (idempotent, seconds
# when nothing changed). Extra arguments: make demo ARGS="--steps 50 --controller dlqr".
SHELL := /bin/bash
.PHONY: bootstrap demo test fuzz lint bench

bootstrap:
	@ros2_ws/bootstrap

demo: bootstrap
	@source ros2_ws/env.sh && slip demo $(ARGS)

test: bootstrap
	@source ros2_ws/env.sh && ruff check . && lint-imports && python -m pytest $(ARGS)

# the property-based tests with many more examples (CI runs this after `make test`)
fuzz: bootstrap
	@source ros2_ws/env.sh && SLIP_FUZZ_EXAMPLES=$${SLIP_FUZZ_EXAMPLES:-400} python -m pytest -m fuzz -q $(ARGS)

lint: bootstrap
	@source ros2_ws/env.sh && ruff check . && lint-imports

bench: bootstrap
	@source ros2_ws/env.sh && slip bench $(ARGS)
