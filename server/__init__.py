"""Everything that runs the lab: control, rigs, the loop, the API, the 3D view, the CLI."""

import os

# The lab's matrices are 4x4 to 8x8: a second BLAS thread only adds wake-ups, and on a
# busy machine its spinning made building the revolve's trackers 5-25 times slower
# (0.13 s with one thread, 0.5-3.4 s with two, load average 10 on 2 cores). Set before
# numpy loads; an explicit OPENBLAS_NUM_THREADS in the environment still wins.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
