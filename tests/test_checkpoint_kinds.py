"""Checkpoint kinds another package registers (``learn.checkpoint_kinds``, entry points
``fwuav.policy_kinds``): ``lab`` provides the ``integral`` kind, so ``learn`` loads an error-integral
checkpoint without importing ``lab``; without ``lab`` such a file is refused in one line while
every committed checkpoint (none of them stateful) still loads."""
from __future__ import annotations

import io
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def integral_file(tmp_path_factory, reference_orbit):
    from lab.error_integral import ErrorIntegral
    from lab.integral_policy import with_error_integral
    from learn.algorithms import BC
    from learn.checkpoints import save_policy
    from learn.demonstrations import synthetic_demonstrations
    from learn.trainers import BayesianLMTrainer

    meta = {"variant": reference_orbit.variant, "orbit": reference_orbit.fingerprint(),
            "scales": reference_orbit.scales.tolist()}
    demos = synthetic_demonstrations(np.random.default_rng(0), n_expert=60, n_zero=10, metadata=meta)
    plain = BC(hidden=3, trainer=BayesianLMTrainer(epochs=2)).train(demos, rng=np.random.default_rng(0), progress=False)[0]
    folder = tmp_path_factory.mktemp("kinds")
    save_policy(plain, folder / "plain.pt")
    return save_policy(with_error_integral(plain, ErrorIntegral(channels=(0, 1))), folder / "integral.pt")


def test_lab_registers_the_integral_kind_through_its_entry_point():
    from lab.error_integral import ErrorIntegral
    from learn.checkpoint_kinds import state_kinds
    from learn.checkpoints import policy_kinds

    assert state_kinds() == {"integral": ErrorIntegral}
    assert policy_kinds() == ("network", "ensemble", "conditioned", "integral")


def test_an_integral_checkpoint_loads_and_a_version_2_file_too(integral_file, tmp_path):
    from lab.error_integral import ErrorIntegral
    from learn.checkpoints import load_policy, read_policy_metadata

    assert read_policy_metadata(integral_file)["kind"] == "integral"
    assert load_policy(integral_file).controller_state == ErrorIntegral(channels=(0, 1))
    payload = torch.load(integral_file, weights_only=True)  # as the version-2 writer made it: no kind field
    payload.pop("kind")
    payload.pop("metadata_checksum")  # the version-2 writer recorded none either
    payload["format_version"] = 2
    buf = io.BytesIO()
    torch.save(payload, buf)
    (tmp_path / "v2.pt").write_bytes(buf.getvalue())
    assert load_policy(tmp_path / "v2.pt").controller_state == ErrorIntegral(channels=(0, 1))
    payload = torch.load(integral_file, weights_only=True)  # a state-feedback file with a stray state field
    payload["kind"] = "network"
    torch.save(payload, tmp_path / "stray.pt")
    with pytest.raises(ValueError, match="corrupt: error_integral in a network checkpoint"):
        load_policy(tmp_path / "stray.pt")


def test_a_policy_with_an_unregistered_state_is_refused_before_it_could_be_saved(integral_file):
    from learn.checkpoints import load_policy
    from learn.learned_policy import LearnedPolicy

    policy = load_policy(integral_file)

    class Foreign:  # the core's protocol, but no registered kind: it could be saved and never loaded
        kind, record_key, size = "foreign", "foreign", 2

        def initial(self, b): return np.zeros((b, 2))  # noqa: E704
        def update(self, z, e): return z  # noqa: E704
        def policy_input(self, e, z): return np.concatenate([e, z], 1)  # noqa: E704
        def to_dict(self): return {}  # noqa: E704

    with pytest.raises(TypeError, match="of no registered kind"):
        LearnedPolicy(policy.network, scales=policy.scales, variant=policy.variant, controller_state=Foreign())


_WITHOUT_LAB = """
import sys
sys.modules["lab"] = None  # as if the lab package were not installed
from pathlib import Path
from learn.checkpoints import load_policy, policy_kinds, read_policy_metadata
assert policy_kinds() == ("network", "ensemble", "conditioned"), policy_kinds()
for p in sorted((Path(sys.argv[2]) / "data" / "policies").rglob("policy.pt")) + [Path(sys.argv[1]).with_name("plain.pt")]:
    load_policy(p)
try:
    read_policy_metadata(sys.argv[1])
except ValueError as err:
    print(err)
"""


def test_without_lab_an_integral_checkpoint_is_refused_in_one_line_and_the_rest_loads(integral_file):
    out = subprocess.run([sys.executable, "-c", _WITHOUT_LAB, str(integral_file), str(ROOT)], capture_output=True,
                         text=True, timeout=300, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    assert out.stdout.count("\n") == 1 and "is a policy of kind 'integral', which no installed package provides" in out.stdout
    assert "known kinds: network, ensemble, conditioned)" in out.stdout
