#!/usr/bin/env python3
"""Time a `viewbank generate` run to its "N frames to process" line (the dataset loaded and every
frame's files checked, before any rendering), sample its peak RSS (VmHWM) then, and kill it.
Works with any viewbank binary, old or new, so start-up can be compared A/B:

    python3 scripts/bench/startup.py BINARY DATASET I/N
"""
import shutil
import subprocess
import sys
import tempfile
import time

binary, ds, part = sys.argv[1:4]
out = tempfile.mkdtemp(prefix="vb-startup-")
t0 = time.time()
p = subprocess.Popen([binary, "generate", ds, "--out", out, "--partition", part, "--views", "1",
                      "--min-coverage", "0"], stderr=subprocess.PIPE, text=True)
try:
    for line in p.stderr:
        if "frames to process" in line:
            t = time.time() - t0
            hwm = [l for l in open(f"/proc/{p.pid}/status") if l.startswith("VmHWM")][0].split()[1]
            print(f"{binary} {part}: {t:.2f} s to start, peak RSS {int(hwm) / 1024:.0f} MB ({line.strip()})")
            break
    else:
        sys.exit(f"{binary} ended without a 'frames to process' line")
finally:
    p.kill()
    p.wait()
    shutil.rmtree(out, ignore_errors=True)
