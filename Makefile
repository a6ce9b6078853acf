# The two commands of the README.
.PHONY: demo test test-fast bench

demo:        ## set up and run the main job: a turntable scan of the bunny on the virtual rig
	bash scripts/demo.sh

test:        ## set up and run every test (fast and slow), as CI does
	bash scripts/test.sh

test-fast:   ## the fast tests only
	bash scripts/test.sh -m "not slow"

bench:       ## each kernel beside its floor and its peer (scikit-image, OpenCV); stream; a view; batch
	bash scripts/setup.sh && .venv/bin/python benchmarks/bench_core.py \
	  && .venv/bin/python benchmarks/bench_stream.py && .venv/bin/python benchmarks/bench_view.py \
	  && .venv/bin/python benchmarks/bench_batch.py
