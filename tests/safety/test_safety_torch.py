"""The torch barriers (:mod:`cadp_gym.safety.torch_barriers`) against the numpy ones, and their gradients."""

from __future__ import annotations

import ast
import inspect

import numpy as np
import pytest
import torch
from numpy.typing import NDArray

from cadp_gym.robot import fr3
from cadp_gym.robot.kinematics import link_frames
from cadp_gym.safety import Barriers, ObstacleField, RobotModel, SafetyLimits, SpeedLimitZone, finite_differences
from cadp_gym.safety import torch_barriers as tbm
from cadp_gym.safety.torch_barriers import TorchBarriers
from cadp_gym.scene import Obstacle, Scene

FloatArray = NDArray[np.float64]
DT = 0.05
RTOL = ATOL = 1e-9  # values against numpy

# All four primitive types, rotated; the sphere moves, the capsule appears at t = 0.2 s.
SCENE = Scene(
    [
        Obstacle("box", (0.5, 0.1, 0.35), (0.08, 0.12, 0.1), quat=(0.9, 0.1, 0.3, 0.2), name="box"),
        Obstacle("sphere", (0.35, -0.3, 0.55), (0.07, 0, 0), velocity=(0.0, 0.6, -0.2), name="ball"),
        Obstacle("cylinder", (0.2, 0.45, 0.4), (0.05, 0.15, 0), quat=(0.7, 0.7, 0.0, 0.1), name="post"),
        Obstacle("capsule", (-0.2, -0.4, 0.6), (0.04, 0.1, 0), quat=(0.8, 0.0, 0.5, 0.3), appear_time=0.2),
        Obstacle("box", (-0.45, 0.2, 0.25), (0.05, 0.05, 0.2), velocity=(0.1, 0.0, 0.0), appear_time=0.1),
    ],
    table_height=0.1,  # high enough to be the closest obstacle of some configurations
)


@pytest.fixture(scope="module")
def model() -> RobotModel:
    return RobotModel.fr3()


@pytest.fixture(scope="module")
def field() -> ObstacleField:
    return ObstacleField(SCENE)


@pytest.fixture(scope="module")
def bar(model: RobotModel, field: ObstacleField) -> Barriers:
    return Barriers(model, field, SafetyLimits())


@pytest.fixture(scope="module")
def tb(model: RobotModel, field: ObstacleField) -> TorchBarriers:
    return TorchBarriers(model, field, SafetyLimits())


def _trajectories(rng: np.random.Generator, b: int, t: int, spread: float = 0.6, step: float = 0.02) -> FloatArray:
    """``b`` smooth random walks of ``t`` waypoints about random poses near the home pose."""
    q0 = fr3.Q_HOME + rng.uniform(-spread, spread, (b, 1, 7))
    q = q0 + np.cumsum(rng.normal(0.0, step, (b, t, 7)), axis=1)
    return np.clip(q, fr3.Q_MIN + 0.01, fr3.Q_MAX - 0.01)


def _configs(rng: np.random.Generator, n: int) -> FloatArray:
    return _trajectories(rng, n, 1)[:, 0]


def _t(x: FloatArray, dtype: torch.dtype = torch.float64, grad: bool = False) -> torch.Tensor:
    return torch.tensor(x, dtype=dtype, requires_grad=grad)


# ---------------------------------------------------------------------- values
def test_module_imports_neither_mujoco_nor_gymnasium() -> None:
    tree = ast.parse(inspect.getsource(tbm))
    names = {a.name.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    names |= {(n.module or "").split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)}
    assert "torch" in names
    assert not names & {"mujoco", "gymnasium"}


@pytest.mark.parametrize("T", [1, 2, 3, 7])
@pytest.mark.parametrize("with_qd0", [False, True])
@pytest.mark.parametrize("per_traj_dt", [False, True])
def test_finite_differences_match_numpy(tb: TorchBarriers, T: int, with_qd0: bool, per_traj_dt: bool) -> None:
    rng = np.random.default_rng(T)
    q = _trajectories(rng, 3, T)
    qd0 = rng.normal(size=(3, 7)) if with_qd0 else None
    dt: float | FloatArray = rng.uniform(0.01, 0.1, 3) if per_traj_dt else DT
    qd, qdd = finite_differences(q, dt, qd0)
    tqd, tqdd = tb.finite_differences(
        _t(q), torch.tensor(dt) if per_traj_dt else float(dt), None if qd0 is None else _t(qd0)
    )
    np.testing.assert_allclose(tqd.numpy(), qd, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(tqdd.numpy(), qdd, rtol=1e-12, atol=1e-10)


def test_frames_centers_and_tcp_match_numpy(tb: TorchBarriers, model: RobotModel) -> None:
    q = _trajectories(np.random.default_rng(1), 4, 5)  # any leading shape
    f = tb.frames(_t(q))
    assert f.shape == (4, 5, 8, 4, 4)
    np.testing.assert_allclose(f.numpy(), link_frames(q), rtol=0, atol=1e-14)
    np.testing.assert_allclose(tb.sphere_centers(f).numpy(), model.sphere_centers(link_frames(q)), rtol=0, atol=1e-14)
    np.testing.assert_allclose(tb.tcp(f).numpy(), model.tcp(link_frames(q)), rtol=0, atol=1e-14)


def test_obstacle_distances_match_field_inside_and_outside(tb: TorchBarriers, field: ObstacleField) -> None:
    rng = np.random.default_rng(2)
    times = rng.uniform(0.0, 0.4, 4000)
    owner = rng.integers(0, field.n, times.size)
    # points scattered around each obstacle's current centre: many inside, many outside
    points = field.pos[owner] + times[:, None] * field.vel[owner] + rng.normal(0.0, 0.12, (times.size, 3))
    ref = field.signed_distances(points, times)
    got = tb.obstacle_distances(_t(points), _t(times)).numpy()
    assert got.shape == (times.size, field.n)
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-12)  # inf where not yet appeared, on both sides
    finite = np.isfinite(ref)
    assert np.all((ref < 0).sum(axis=0) > 10) and np.all(((ref > 0) & finite).sum(axis=0) > 10)
    assert np.any(~finite[:, 3]) and np.any(~finite[:, 4])


def test_sphere_distances_and_sdf_match_numpy(tb: TorchBarriers, bar: Barriers, model: RobotModel) -> None:
    rng = np.random.default_rng(3)
    q = _configs(rng, 200)
    times = rng.uniform(0.0, 0.5, 200)
    centers = model.sphere_centers(model.frames(q))
    d_obs, d_tab = bar.sphere_distances(centers, times)
    t_obs, t_tab = tb.sphere_distances(_t(centers), _t(times))
    np.testing.assert_allclose(t_obs.numpy(), d_obs, rtol=0, atol=1e-12)
    np.testing.assert_allclose(t_tab.numpy(), d_tab, rtol=0, atol=1e-12)
    value, _, obstacle = bar.sdf(q, times)
    np.testing.assert_allclose(tb.sdf(_t(q), _t(times)).numpy(), value, rtol=0, atol=1e-12)
    np.testing.assert_allclose(tb.sdf(_t(q), 0.3).numpy(), bar.sdf(q, 0.3)[0], rtol=0, atol=1e-12)
    assert set(np.unique(obstacle)) >= {-1, 0, 1, 2, 3}  # the table and every primitive type are closest somewhere


@pytest.mark.parametrize("t0", [0.0, 0.12])
def test_evaluate_matches_numpy(tb: TorchBarriers, bar: Barriers, t0: float) -> None:
    rng = np.random.default_rng(4)
    q = _trajectories(rng, 6, 12)
    qd0 = rng.normal(0.0, 0.3, (6, 7))
    ref = bar.evaluate(q, DT, t0=t0, qd0=qd0)
    got = tb.evaluate(_t(q), DT, t0=t0, qd0=_t(qd0))
    assert set(got) == {"collision", "joint", "velocity", "torque"}
    for name, value in ref.values.items():
        assert got[name].shape == (6, 12) and got[name].dtype == torch.float64
        np.testing.assert_allclose(got[name].numpy(), value, rtol=RTOL, atol=ATOL, err_msg=name)
    np.testing.assert_allclose(tb.composite(got).numpy(), ref.min_barrier, rtol=RTOL, atol=ATOL)
    # an obstacle of every kind (and the table) is the closest somewhere
    assert set(np.unique(ref.closest_obstacle)) >= {-1, 0, 1, 2}


def test_evaluate_matches_numpy_per_trajectory_dt_start_and_bad_waypoints(tb: TorchBarriers, bar: Barriers) -> None:
    rng = np.random.default_rng(5)
    q = _trajectories(rng, 4, 9)
    q[1, 4, 2] = np.nan
    q[3, 0, 0] = np.inf
    dt = rng.uniform(0.02, 0.08, 4)
    for start in (0, 3, 8):
        ref = bar.evaluate(q, dt, t0=0.05, start=start)
        got = tb.evaluate(_t(q), torch.tensor(dt), t0=0.05, start=start)
        for name, value in ref.values.items():
            np.testing.assert_allclose(got[name].numpy(), value, rtol=RTOL, atol=ATOL, err_msg=f"{name}, start={start}")
    # start = T: nothing evaluated (numpy's evaluate raises here: it cannot reshape 0 waypoints)
    composite = tb.composite(tb.evaluate(_t(q), torch.tensor(dt), start=9)).numpy()
    finite = np.all(np.isfinite(q), axis=2)
    assert np.all(composite[finite] == np.inf) and np.all(composite[~finite] == -np.inf)


def test_evaluate_with_speed_zones_matches_numpy(model: RobotModel, field: ObstacleField) -> None:
    rng = np.random.default_rng(6)
    q = _trajectories(rng, 8, 10, step=0.05)
    tcp = model.tcp(model.frames(q[:, 0]))
    zones = (
        SpeedLimitZone(tuple(tcp[0]), (0.3, 0.3, 0.3), 0.2),
        SpeedLimitZone(tuple(tcp[1]), (0.1, 0.2, 0.15), 0.4),
    )
    limits = SafetyLimits(speed_zones=zones, joint_margin=0.05, delta_safe=0.03)
    ref = Barriers(model, field, limits).evaluate(q, DT)
    got = TorchBarriers(model, field, limits).evaluate(_t(q), DT)
    for name, value in ref.values.items():
        np.testing.assert_allclose(got[name].numpy(), value, rtol=RTOL, atol=ATOL, err_msg=name)
    default = Barriers(model, field, SafetyLimits()).evaluate(q, DT).values["velocity"]
    assert np.any(ref.values["velocity"] < default)  # the zones lowered the limit somewhere


@pytest.mark.parametrize("table", [None, 0.0])
@pytest.mark.parametrize("check_table", [True, False])
def test_empty_scene_and_table_switches(model: RobotModel, table: float | None, check_table: bool) -> None:
    f = ObstacleField(Scene([], table_height=table))
    limits = SafetyLimits(check_table=check_table)
    q = _trajectories(np.random.default_rng(7), 3, 4)
    ref = Barriers(model, f, limits).evaluate(q, DT)
    got = TorchBarriers(model, f, limits).evaluate(_t(q), DT)
    for name, value in ref.values.items():
        np.testing.assert_allclose(got[name].numpy(), value, rtol=RTOL, atol=ATOL, err_msg=name)
    assert np.all(np.isinf(got["collision"].numpy())) == (table is None or not check_table)


def test_inverse_dynamics_matches_pinocchio_and_numpy(tb: TorchBarriers, model: RobotModel) -> None:
    rng = np.random.default_rng(8)
    q = rng.uniform(fr3.Q_MIN, fr3.Q_MAX, (30, 7))
    qd = rng.normal(0.0, 1.0, (30, 7))
    qdd = rng.normal(0.0, 3.0, (30, 7))
    got = tb.inverse_dynamics(_t(q), _t(qd), _t(qdd)).numpy()
    np.testing.assert_allclose(got, model.rnea(q, qd, qdd), rtol=0, atol=1e-9)
    np.testing.assert_allclose(got, model.inverse_dynamics(q, qd, qdd), rtol=0, atol=1e-9)
    batched = tb.inverse_dynamics(_t(q.reshape(5, 6, 7)), _t(qd.reshape(5, 6, 7)), _t(qdd.reshape(5, 6, 7)))
    np.testing.assert_allclose(batched.numpy().reshape(30, 7), got, rtol=0, atol=1e-12)


# ---------------------------------------------------------------------- gradients
def _smooth_configs(rng: np.random.Generator, bar: Barriers, n: int, times: float, gap: float = 1e-3) -> FloatArray:
    """``n`` configurations whose closest (sphere, obstacle) pair beats the second by ``gap``."""
    out: list[FloatArray] = []
    while len(out) < n:
        q = _configs(rng, 1)
        centers = bar.model.sphere_centers(bar.model.frames(q))
        d_obs, d_tab = bar.sphere_distances(centers, np.array([times]))
        both = np.sort(np.concatenate([d_obs, d_tab[:, :, None]], axis=2).ravel())
        if both[1] - both[0] > gap:
            out.append(q[0])
    return np.array(out)


def test_gradcheck_sdf(tb: TorchBarriers, bar: Barriers) -> None:
    q = _smooth_configs(np.random.default_rng(9), bar, 4, 0.3)
    times = torch.full((4,), 0.3, dtype=torch.float64)
    assert torch.autograd.gradcheck(lambda x: tb.sdf(x, times), (_t(q, grad=True),), eps=1e-6, atol=1e-7)


def test_gradcheck_every_sphere_obstacle_pair(tb: TorchBarriers) -> None:
    """All pairs (each primitive type, moving and static) at a time when all are present."""
    q = _configs(np.random.default_rng(10), 2)
    times = torch.tensor([0.25, 0.35], dtype=torch.float64)

    def pairs(x: torch.Tensor) -> torch.Tensor:
        d_obs, d_tab = tb.sphere_distances(tb.sphere_centers(tb.frames(x)), times)
        return torch.cat([d_obs.flatten(1), d_tab[:, tb.table_spheres]], dim=1)

    assert torch.autograd.gradcheck(pairs, (_t(q, grad=True),), eps=1e-6, atol=1e-7, fast_mode=True)


def test_gradcheck_primitives_wrt_points_and_time(tb: TorchBarriers, field: ObstacleField) -> None:
    rng = np.random.default_rng(11)
    owner = np.repeat(np.arange(field.n), 6)
    times = rng.uniform(0.3, 0.5, owner.size)  # after every appear time
    points = field.pos[owner] + times[:, None] * field.vel[owner] + rng.normal(0.0, 0.1, (owner.size, 3))
    assert np.any(field.signed_distances(points, times) < 0)  # some points inside
    assert torch.autograd.gradcheck(
        tb.obstacle_distances, (_t(points, grad=True), _t(times, grad=True)), eps=1e-6, atol=1e-7
    )


@pytest.mark.parametrize("name", ["velocity", "torque"])
def test_gradcheck_trajectory_barriers(tb: TorchBarriers, name: str) -> None:
    q = _trajectories(np.random.default_rng(12), 2, 5)
    qd0 = torch.tensor(np.random.default_rng(13).normal(0.0, 0.2, (2, 7)))
    assert torch.autograd.gradcheck(
        lambda x: tb.evaluate(x, DT, qd0=qd0)[name], (_t(q, grad=True),), eps=1e-6, atol=1e-6, rtol=1e-5
    )


def test_sdf_gradient_matches_numpy_analytic(tb: TorchBarriers, bar: Barriers) -> None:
    rng = np.random.default_rng(14)
    q = _configs(rng, 40)
    times = rng.uniform(0.0, 0.5, 40)
    value, grad = bar.collision_gradient(q, times)
    x = _t(q, grad=True)
    b_col = tb.sdf(x, _t(times)) - tb.limits.delta_safe
    (g,) = torch.autograd.grad(b_col.sum(), x)
    np.testing.assert_allclose(b_col.detach().numpy(), value, rtol=0, atol=1e-12)
    np.testing.assert_allclose(g.numpy(), grad, rtol=0, atol=1e-8)


def test_gradients_finite_at_degenerate_points(tb: TorchBarriers, field: ObstacleField) -> None:
    """Centres, axes and faces of the primitives: sqrt(0) and ties must not give NaN."""
    t = 0.3
    centers = field.pos + t * field.vel
    axis = field.rot[:, :, 2]  # local z in world
    on_axis = centers + 0.5 * field.sizes[:, 1:2] * axis
    points = _t(np.concatenate([centers, on_axis]), grad=True)
    d = tb.obstacle_distances(points, t)
    (g,) = torch.autograd.grad(d.sum(), points)
    assert torch.isfinite(d).all() and torch.isfinite(g).all()
    # a trajectory at rest: zero velocities everywhere
    q = torch.tensor(np.tile(fr3.Q_HOME, (2, 4, 1)), requires_grad=True)
    loss = sum(v.sum() for v in tb.evaluate(q, DT).values())
    assert isinstance(loss, torch.Tensor)
    (gq,) = torch.autograd.grad(loss, q)
    assert torch.isfinite(gq).all()


# ---------------------------------------------------------------------- shapes and dtypes
def test_empty_batch(tb: TorchBarriers) -> None:
    q = torch.zeros((0, 6, 7), dtype=torch.float64, requires_grad=True)
    out = tb.evaluate(q, DT)
    assert all(v.shape == (0, 6) for v in out.values())
    assert tb.composite(out).shape == (0, 6)
    (g,) = torch.autograd.grad(tb.composite(out).sum(), q)
    assert g.shape == (0, 6, 7)
    assert tb.sdf(torch.zeros((0, 7), dtype=torch.float64)).shape == (0,)
    assert tb.inverse_dynamics(*(torch.zeros((0, 7)),) * 3).shape == (0, 7)


@pytest.mark.parametrize("with_qd0", [False, True])
def test_single_waypoint(tb: TorchBarriers, bar: Barriers, with_qd0: bool) -> None:
    rng = np.random.default_rng(15)
    q = _trajectories(rng, 3, 1)
    qd0 = rng.normal(0.0, 0.5, (3, 7)) if with_qd0 else None
    ref = bar.evaluate(q, DT, qd0=qd0)
    x = _t(q, grad=True)
    got = tb.evaluate(x, DT, qd0=None if qd0 is None else _t(qd0))
    for name, value in ref.values.items():
        assert got[name].shape == (3, 1)
        np.testing.assert_allclose(got[name].detach().numpy(), value, rtol=RTOL, atol=ATOL, err_msg=name)
    (g,) = torch.autograd.grad(tb.composite(got).sum(), x)
    assert torch.isfinite(g).all()


def test_float32_close_to_float64(model: RobotModel, field: ObstacleField, tb: TorchBarriers) -> None:
    tb32 = TorchBarriers(model, field, SafetyLimits(), dtype=torch.float32)
    rng = np.random.default_rng(16)
    q = _trajectories(rng, 5, 8)
    x32 = _t(q, torch.float32, grad=True)
    got32 = tb32.evaluate(x32, DT, t0=0.1)
    got64 = tb.evaluate(_t(q), DT, t0=0.1)
    for name in got64:
        a, b = got32[name], got64[name]
        assert a.dtype == torch.float32
        scale = max(1.0, float(b.abs().max()))
        np.testing.assert_allclose(a.detach().double().numpy(), b.numpy(), rtol=1e-4, atol=1e-4 * scale, err_msg=name)
    (g,) = torch.autograd.grad(tb32.composite(got32).sum(), x32)
    assert g.dtype == torch.float32 and torch.isfinite(g).all()
    qc = _configs(rng, 20)
    np.testing.assert_allclose(tb32.sdf(_t(qc, torch.float32)).double().numpy(), tb.sdf(_t(qc)).numpy(), atol=1e-5)
