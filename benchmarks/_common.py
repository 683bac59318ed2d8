"""What the benchmark scripts share: where the repository and the test data are, and how a child
process reports its peak memory."""

import os
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# ../shared/data beside the checkout, or RPCA_TORCH_DATA.
DATA = Path(os.environ.get("RPCA_TORCH_DATA", ROOT.parent / "shared" / "data"))

# Source of a peak_mb() for the code strings that benchmarks run in child processes. VmHWM, not
# ru_maxrss: Linux carries a parent's ru_maxrss into its children.
PEAK_MB_SOURCE = '''
def peak_mb():
    return next(int(line.split()[1]) for line in open("/proc/self/status") if line.startswith("VmHWM")) / 1024
'''
