"""A stand-in for ``experiments.run`` under ``experiments.launch --module``
(no JAX): reports the signals it gets, and fails on request.

Arguments: what the launcher passes (``... --process-id I``), after
``fail=I:CODE`` (process I exits with CODE at once; the others wait).
Each process prints ``process I got SIGNAME`` and exits 128 + the signal.
"""

import signal
import sys
import time

argv = sys.argv[1:]
me = int(argv[argv.index("--process-id") + 1])
fail = next((a.split("=", 1)[1] for a in argv if a.startswith("fail=")), None)
if fail is not None and int(fail.split(":")[0]) == me:
    sys.exit(int(fail.split(":")[1]))


def report(signum, frame):
    print(f"process {me} got {signal.Signals(signum).name}", flush=True)
    sys.exit(128 + signum)


signal.signal(signal.SIGINT, report)
signal.signal(signal.SIGTERM, report)
print(f"process {me} ready", flush=True)
while True:
    time.sleep(0.05)
