# The two commands a newcomer needs; both do their own set-up (scripts/setup.sh).
# `make pi` (not part of `make test`): the Raspberry Pi build, see deploy/README.md.
.PHONY: demo test pi
demo:
	scripts/demo.sh
test:
	scripts/test.sh
pi:
	deploy/cross-build.sh --smoke --deb
