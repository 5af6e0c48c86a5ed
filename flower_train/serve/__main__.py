"""`python -m flower_train.serve`: flower_train/serve/server.py's command line."""

import sys

from flower_train.serve.server import main

sys.exit(main())
