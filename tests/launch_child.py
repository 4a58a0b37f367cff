"""A stand-in for ``experiments.run`` under ``experiments.launch --module``
(no JAX): reports the signals it gets, and fails on request.

Arguments: what the launcher passes (``... --process-id I``), after
``fail=I:CODE`` (process I exits with CODE at once; the others wait).
Each process prints ``process I got SIGNAME`` and exits 128 + the signal.
"""

import os
import signal
import sys
import time

argv = sys.argv[1:]
me = int(argv[argv.index("--process-id") + 1])
fail = next((a.split("=", 1)[1] for a in argv if a.startswith("fail=")), None)
if fail is not None and int(fail.split(":")[0]) == me:
    sys.exit(int(fail.split(":")[1]))


def say(line: str) -> None:
    """One line in one write: a pipe's write of under PIPE_BUF bytes is atomic,
    so the two processes' lines never interleave (an unbuffered ``print``
    writes the text and its newline apart)."""
    os.write(sys.stdout.fileno(), (line + "\n").encode())


def report(signum, frame):
    say(f"process {me} got {signal.Signals(signum).name}")
    sys.exit(128 + signum)


signal.signal(signal.SIGINT, report)
signal.signal(signal.SIGTERM, report)
say(f"process {me} ready")
while True:
    time.sleep(0.05)
