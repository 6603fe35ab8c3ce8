# The two commands a newcomer needs; both do their own set-up (scripts/setup.sh).
.PHONY: demo test
demo:
	scripts/demo.sh
test:
	scripts/test.sh
