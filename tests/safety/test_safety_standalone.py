"""The safety core stands alone: shield, verifier, barriers and controllers import and decide
with neither gymnasium nor MuJoCo importable (a robot's own stack need not carry the simulator)."""

from __future__ import annotations

import subprocess
import sys
import textwrap

_SCRIPT = textwrap.dedent(
    """
    import sys

    class _Absent:
        def find_spec(self, name, path=None, target=None):
            if name.split(".")[0] in ("gymnasium", "mujoco"):
                raise ModuleNotFoundError(f"No module named {name!r}", name=name)
            return None

    sys.meta_path.insert(0, _Absent())

    import numpy as np

    from cadp_gym.robot.kinematics import tcp_position
    from cadp_gym.safety.limits import SafetyLimits
    from cadp_gym.safety.shield import Shield, ShieldConfig
    from cadp_gym.safety.smc import SlidingModeController
    from cadp_gym.safety.verify import BatchVerifier
    from cadp_gym.scene import Obstacle, Scene

    lim = SafetyLimits()
    q = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.8])
    into = q + np.array([0.0, 0.05, 0.0, 0.05, 0.0, 0.0, 0.0])  # a step of the tool 1.6 cm along u
    u = tcp_position(into) - tcp_position(q)
    u /= np.linalg.norm(u)
    box = Scene([Obstacle("box", tcp_position(q) + 0.14 * u, (0.04, 0.04, 0.04))])  # just clear of it now

    def decide(target):
        shield = Shield(BatchVerifier(box, lim, t0=0.0), lim, ShieldConfig(dt=0.1), t=0.0)
        return shield.decide(q, np.zeros(7), target)

    away, push = decide(q - (into - q)), decide(into)
    smc = SlidingModeController(limits=lim)
    tau = smc(0.0, q, np.zeros(7), q, np.zeros(7), np.zeros(7))
    assert not any(m.split(".")[0] in ("gymnasium", "mujoco") for m in sys.modules)
    print(away.intervened, push.intervened, push.min_barrier >= 0.0, np.all(np.isfinite(tau)), tau.shape)
    """
)


def test_the_shield_decides_without_gymnasium_or_mujoco() -> None:
    out = subprocess.run([sys.executable, "-c", _SCRIPT], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    # the step away from the box passes untouched; the step towards it is changed, and what is
    # executed keeps its margin; the controller gives finite torques
    assert out.stdout.split() == ["False", "True", "True", "True", "(7,)"]
