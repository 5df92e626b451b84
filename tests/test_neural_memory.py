"""Peak memory of a neural filter query stays flat in the batch size (queries run in chunks)."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

BUDGET_MIB = 1024

# Run in a fresh process: its resident-set peak is then this query's, torch's C++ allocations included
# (tracemalloc sees only Python's). Extra = peak after the call - resident size just before it, an upper
# bound on what the call itself added.
CHILD = textwrap.dedent("""
    import json, resource
    import numpy as np, torch
    from robustreach.filter import SafetyFilter
    from robustreach.neural.networks import NetworkConfig, ValueNetwork
    from robustreach.neural.value import NeuralValue
    from robustreach.systems import InvertedPendulum
    from robustreach.uncertainty.model import system_model

    def rss_mib():
        with open("/proc/self/statm") as fh:
            return int(fh.read().split()[1]) * resource.getpagesize() / 2**20

    torch.manual_seed(0)
    system = InvertedPendulum()
    net = ValueNetwork(NetworkConfig("siren", (64, 64)), system.domain, 0.7)
    value = NeuralValue.from_model(net, system_model(system), system, table_resolution=51)
    filt = SafetyFilter(value)
    g = np.random.default_rng(0)
    lo, hi = np.array(system.domain.lo), np.array(system.domain.hi)
    x = g.uniform(lo, hi, size=(1_000_000, 2))
    u = np.zeros((1_000_000, 1))
    filt.filter(x[:50_000], u[:50_000])  # warm up (allocator pools, lazy imports)
    before = rss_mib()
    control, flag = filt.filter(x, u)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(json.dumps({"extra_mib": peak - before, "rows": int(control.shape[0]), "flagged": int(flag.sum())}))
""")


def test_a_million_states_through_the_neural_filter_stay_under_a_gibibyte_extra():
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run([sys.executable, "-c", CHILD], capture_output=True, text=True, timeout=600, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = json.loads(proc.stdout.strip().splitlines()[-1])
    assert report["rows"] == 1_000_000 and 0 < report["flagged"] < 1_000_000
    assert report["extra_mib"] < BUDGET_MIB, report
