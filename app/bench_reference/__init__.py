"""The kernel of commit 8197ca7 (before it was split into small functions), kept for one use:
`scripts/bench-kernel` runs it and today's kernel on the same packed robots, alternating in one
process, and checks that both give the same numbers bit for bit. Nothing else imports it.

Why a copy rather than a `git show` at bench time: the two kernels then run in one process on
the very same arrays (the tightest A/B a 2-core machine shared with others allows), and the
benchmark needs no git checkout (an installed package or an image has none). Each file holds the
compiled functions of the file of the same name in sim/ at that commit, verbatim but for the
imports (kernel.py, pid.py, noise.py, fastmath.py and layout.py whole). `layout.py` is that
commit's column layout: the benchmark refuses to run if sim.layout has moved a column since.
"""
