#!/usr/bin/env python3
"""Runs a command and prints {"wall_s", "max_rss_mb", "rc", "stdout"} as JSON (peak RSS of the
child via getrusage). usage: measure.py CMD [ARGS...]"""
import json
import resource
import subprocess
import sys
import time

t0 = time.perf_counter()
p = subprocess.run(sys.argv[1:], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
wall = time.perf_counter() - t0
rss_kb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
print(json.dumps({"wall_s": wall, "max_rss_mb": rss_kb / 1024, "rc": p.returncode, "stdout": p.stdout}))
