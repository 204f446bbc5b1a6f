"""The tests' one guard against a hung child process (issue 27 item 8).

A guard, not a speed check: no test fails because the machine is slow.  ``HANG_S`` is the
longest a test waits on a child (a CLI run, a benchmark's ``--quick``, a line it should
print) before calling it hung: an hour, over 30 times the slowest child's time on a quiet
2-core machine (36 s) and still far above it at load 8-12, where the old 240 s limit of
``test_benchmarks_quick`` failed a run that passes alone in 36 s.
"""

#: seconds a test waits on a child process before it is called hung
HANG_S = 3600
