"""The command lines: plain-text --help (cadp_gym.cli.plain) for every entry point that uses it."""

from __future__ import annotations

import importlib
import re

import pytest

from cadp_gym.cli import plain

# Every module whose main(argv) builds its parser from its docstring through plain()
# (benchmarks.quick, benchmarks.paper and policies.path_diffusion.pretrained are owned elsewhere).
CLIS = (
    "cadp_gym.show",
    "policies.diffusion.pretrained",
    "policies.diffusion.train",
    "policies.rl.train",
    "policies.expert.collect",
    "benchmarks.control_tick",
    "benchmarks.diffusion_inference",
    "benchmarks.diffusion_policy",
    "benchmarks.diffusion_quality",
    "benchmarks.env_throughput",
    "benchmarks.evaluate",
    "benchmarks.expert_planner",
    "benchmarks.gradient_norms",
    "benchmarks.path_policy",
    "benchmarks.qp_baseline",
    "benchmarks.smc_claims",
    "benchmarks.verification",
    "benchmarks.wrapper_safety",
)
MARKUP = re.compile(r"``|:[a-z]+:`|(?<![\w`])`[^`\s][^`]*`")


@pytest.mark.parametrize(
    ("rest", "text"),
    [
        ("``python -m x`` runs", "python -m x runs"),
        (":class:`~cadp_gym.wrappers.CADPSafetyWrapper`", "CADPSafetyWrapper"),
        (":func:`cadp_gym.robot.kinematics.tcp_position`", "cadp_gym.robot.kinematics.tcp_position"),
        (":meth:`DiffusionPolicy.predict_action_chunk`", "DiffusionPolicy.predict_action_chunk"),
        (":ref:`the table <table-i>` and :mod:`~a.b`", "the table and b"),
        (r":math:`(t_s + 1)\,\Delta t`", r"(t_s + 1)\,\Delta t"),
        ("the `default role`, ``a`` and ``b``", "the default role, a and b"),
        ("Usage::\n\n    python -m x\n", "Usage:\n\n    python -m x\n"),
        ("text\n\n::\n\n    code\n", "text\n\n\n    code\n"),
        ("Eq. 2:\n\n.. math::\n\n    h(q) \\ge 0\n", "Eq. 2:\n\n\n    h(q) \\ge 0\n"),
        ("no markup: a * b, f(x) = y", "no markup: a * b, f(x) = y"),
        (None, ""),
    ],
)
def test_plain_strips_the_rest_markup(rest: str | None, text: str) -> None:
    assert plain(rest) == text


@pytest.mark.parametrize("module", CLIS)
def test_help_is_plain_text(module: str, capsys: pytest.CaptureFixture[str]) -> None:
    main = importlib.import_module(module).main
    with pytest.raises(SystemExit) as done:
        main(["--help"])
    assert done.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith("usage: python -m ")
    hits = [line for line in out.splitlines() if MARKUP.search(line)]
    assert not hits, f"reST markup in {module} --help: {hits}"
