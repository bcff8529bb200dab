.PHONY: test demo setup bench lock
setup:
	scripts/setup
test:
	scripts/test
demo:
	scripts/demo
bench:
	scripts/setup && .venv/bin/python benchmarks/decode.py
lock:
	scripts/lock
