"""Peak memory of a neural filter query stays flat in the batch size (queries run in chunks)."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

BUDGET_MIB = 1024

# Each query runs in a fresh process, whose resident-set peak (torch's C++ allocations included; tracemalloc
# sees only Python's) is then set by that query. Extra = peak of a 1M-state query - peak of a 50k-state one:
# two peaks, not peak - current size, because the kernel may reclaim idle pages between them (a shrunken
# "current size" made a flat query look like 1.1 GiB under memory pressure).
CHILD = textwrap.dedent("""
    import json, resource, sys
    import numpy as np, torch
    from robustreach.filter import SafetyFilter
    from robustreach.neural.networks import NetworkConfig, ValueNetwork
    from robustreach.neural.value import NeuralValue
    from robustreach.systems import InvertedPendulum
    from robustreach.uncertainty.model import system_model

    torch.manual_seed(0)
    system = InvertedPendulum()
    net = ValueNetwork(NetworkConfig("siren", (64, 64)), system.domain, 0.7)
    value = NeuralValue.from_model(net, system_model(system), system, table_resolution=51)
    filt = SafetyFilter(value)
    g = np.random.default_rng(0)
    lo, hi = np.array(system.domain.lo), np.array(system.domain.hi)
    rows = int(sys.argv[1])
    x = g.uniform(lo, hi, size=(1_000_000, 2))[:rows]  # the same states in both processes
    u = np.zeros((rows, 1))
    control, flag = filt.filter(x, u)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(json.dumps({"peak_mib": peak, "rows": int(control.shape[0]), "flagged": int(flag.sum())}))
""")


def test_a_million_states_through_the_neural_filter_stay_under_a_gibibyte_extra():
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    reports = {}
    for rows in (50_000, 1_000_000):
        proc = subprocess.run([sys.executable, "-c", CHILD, str(rows)], capture_output=True, text=True, timeout=600,
                              env=env)
        assert proc.returncode == 0, proc.stderr[-3000:]
        reports[rows] = json.loads(proc.stdout.strip().splitlines()[-1])
    big, small = reports[1_000_000], reports[50_000]
    assert big["rows"] == 1_000_000 and 0 < big["flagged"] < 1_000_000
    # The inputs alone are 1M x 3 float64 (23 MiB) and the outputs alike: the rest must not grow with the batch.
    assert big["peak_mib"] - small["peak_mib"] < BUDGET_MIB, reports
