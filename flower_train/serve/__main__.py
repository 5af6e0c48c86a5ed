"""`python -m flower_train.serve`: flower_train/serve/server.py's command line.

The process ends with ``os._exit`` once main() has returned (SIGTERM makes it return 0) and the streams are
flushed: after a SIGTERM, interpreter finalization with the (daemon) connection threads and torch's
native thread pools still alive could abort in C++ ("terminate called without an active
exception", exit -6) instead of exiting 0.
"""

import os
import sys

from flower_train.serve.server import main

try:
    code = main()
except SystemExit as e:  # argparse's --help and usage errors
    code = e.code if isinstance(e.code, int) else (0 if e.code is None else 2)
sys.stdout.flush()
sys.stderr.flush()
os._exit(code)
