#!/usr/bin/env python3
"""Runs a command and prints {"wall_s", "cpu_s", "max_rss_mb", "rc", "stdout"} as JSON (CPU
seconds, user + system, and peak RSS of the child via getrusage). usage: measure.py CMD [ARGS...]"""
import json
import resource
import subprocess
import sys
import time

t0 = time.perf_counter()
p = subprocess.run(sys.argv[1:], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
wall = time.perf_counter() - t0
ru = resource.getrusage(resource.RUSAGE_CHILDREN)
print(json.dumps({"wall_s": wall, "cpu_s": ru.ru_utime + ru.ru_stime, "max_rss_mb": ru.ru_maxrss / 1024,
                  "rc": p.returncode, "stdout": p.stdout}))
