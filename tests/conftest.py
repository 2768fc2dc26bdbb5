import os
import sys

# Tests run against the source tree when the package is not installed.
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
os.environ.setdefault("MPLBACKEND", "Agg")
# Tests never read or write the user's persistent compilation cache (tests/test_cache.py
# turns it on in subprocesses, inside a temporary folder).
os.environ["FDSJAX_NO_CACHE"] = "1"
