"""companion: time-varying formation control for PX4 swarms (see README)."""

import os

__version__ = "0.1.0"

# The swarm's matrices are small (a few hundred rows at most), and OpenBLAS's worker threads cost more than they
# save on them: `companion check` of examples/swarm12_polygon.yaml took 8 s and 15 CPU-s with two threads, 4 s
# and 4 CPU-s with one. Set before numpy loads (importing companion first); a user's own setting wins.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
