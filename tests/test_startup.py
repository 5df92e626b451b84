"""A robot's start-up: ``from robustreach import SafetyFilter``, load the shipped grid checkpoint, one
``filter`` call, with no torch imported (a property of the import graph, not a timing). Torch users keep
tensors: a tensor in gives a tensor out, even when torch is imported after the filter was loaded.

Each case runs in a fresh interpreter, since this test session has imported torch already.
"""
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import torch

from robustreach.filter import SafetyFilter

CHECKPOINT = Path(__file__).resolve().parents[1] / "checkpoints" / "pendulum" / "robust_grid.npz"
STATES = [[0.1, 0.2], [1.5, -2.0], [-1.7, 3.0]]  # inside, and near the edge of the safe set
NOMINAL = [0.0, 0.2, -0.25]

START_UP = f"""
import json, sys
import numpy as np
from robustreach import SafetyFilter
f = SafetyFilter.from_checkpoint({str(CHECKPOINT)!r})
answers = [f.filter(np.array(x), np.array([u])) for x, u in zip({STATES!r}, {NOMINAL!r})]
print(json.dumps({{"torch": "torch" in sys.modules,
                   "neural": "robustreach.neural.value" in sys.modules,
                   "answers": [[u.tolist(), bool(i)] for u, i in answers]}}))
"""

TENSORS_LATER = f"""
import json, sys
import numpy as np
from robustreach import SafetyFilter
f = SafetyFilter.from_checkpoint({str(CHECKPOINT)!r})
f.filter(np.array([0.1, 0.2]), np.array([0.0]))
before = "torch" in sys.modules
import torch
out = {{"before": before}}
for name, dtype in (("float32", torch.float32), ("float64", torch.float64)):
    x, u = torch.tensor({STATES!r}, dtype=dtype), torch.tensor({NOMINAL!r}, dtype=dtype)[:, None]
    control, intervened = f.filter(x, u)
    one, one_flag = f.filter(x[0], u[0])
    out[name] = {{"types": [type(a).__module__ + "." + type(a).__name__ for a in (control, intervened, one, one_flag)],
                  "dtypes": [str(control.dtype), str(intervened.dtype), str(one.dtype), str(one_flag.dtype)],
                  "control": control.tolist(), "intervened": intervened.tolist(), "one": one.tolist()}}
print(json.dumps(out))
"""


def run(code: str) -> dict:
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, check=False)
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout.strip().splitlines()[-1])


def reference() -> tuple[np.ndarray, np.ndarray]:
    """The same decisions in this process (numpy batch), to check the subprocesses' numbers."""
    f = SafetyFilter.from_checkpoint(CHECKPOINT)
    return f.filter(np.array(STATES), np.array(NOMINAL)[:, None])


def test_the_grid_filter_starts_up_without_torch():
    got = run(START_UP)
    assert got["torch"] is False and got["neural"] is False
    control, intervened = reference()
    assert np.array_equal([u for u, _ in got["answers"]], control)
    assert [i for _, i in got["answers"]] == intervened.tolist()
    assert intervened.any() and not intervened.all()  # the cases exercise both branches of the filter


def test_a_tensor_in_gives_a_tensor_out_when_torch_comes_after_the_filter():
    got = run(TENSORS_LATER)
    assert got["before"] is False
    control, intervened = reference()
    for name in ("float32", "float64"):
        case = got[name]
        assert case["types"] == ["torch.Tensor"] * 4
        assert case["dtypes"] == [f"torch.{name}", "torch.bool", f"torch.{name}", "torch.bool"]
        assert np.allclose(case["control"], control, atol=1e-6)
        assert case["intervened"] == intervened.tolist()
        assert np.allclose(case["one"], control[0], atol=1e-6)


def test_tensors_in_process_keep_their_kind():
    f = SafetyFilter.from_checkpoint(CHECKPOINT)
    x = torch.tensor(STATES, dtype=torch.float64)
    u, flag = f.filter(x, torch.tensor(NOMINAL, dtype=torch.float64)[:, None])
    assert isinstance(u, torch.Tensor) and u.dtype == torch.float64 and flag.dtype == torch.bool
    assert isinstance(f.value(x[0]), torch.Tensor) and f.value(x[0]).ndim == 0
    assert np.allclose(u.numpy(), reference()[0])
