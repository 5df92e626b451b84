"""``robustreach reproduce``: the paper's studies."""
from __future__ import annotations

from .registry import command


def _pendulum_study_type():
    from ..experiments.pendulum import PendulumStudyConfig
    return PendulumStudyConfig


@command("reproduce pendulum", "Reproduce the paper's pendulum study: safe sets, baselines, ablation over M.",
         {"study": _pendulum_study_type()},
         {"out": (str, "results/pendulum", "output directory"),
          "quick": (bool, False, "reduced run: coarser grid, M in {100, 300, 1000}, one seed")})
def reproduce_pendulum(study, out: str, quick: bool, resolved_config: dict) -> None:
    from ..experiments.pendulum import run_pendulum_study

    run_pendulum_study(study.quick() if quick else study, out)


def _turtlebot_study_type():
    from ..experiments.turtlebot import TurtleBotStudyConfig
    return TurtleBotStudyConfig


@command("reproduce turtlebot", "Reproduce the paper's TurtleBot study on the simulated payload vehicle.",
         {"study": _turtlebot_study_type()},
         {"out": (str, "results/turtlebot", "output directory"),
          "quick": (bool, False, "reduced run: smaller nets, fewer steps, coarser grids")})
def reproduce_turtlebot(study, out: str, quick: bool, resolved_config: dict) -> None:
    from ..experiments.turtlebot import run_turtlebot_study

    run_turtlebot_study(study.quick() if quick else study, out)


def _gym_study_type():
    from ..experiments.gym_config import GymStudyConfig
    return GymStudyConfig


@command("reproduce gym", "Safety under sample and hold on an unmodified gymnasium env (MuJoCo's cart-pole).",
         {"study": _gym_study_type()},
         {"env": (str, "InvertedPendulum-v5", "gymnasium id (its declared system: study.system or built in)"),
          "out": (str, "results/gym", "output directory"),
          "quick": (bool, False, "reduced run: 21^4 grids, a short neural fit, 50 episodes a policy")})
def reproduce_gym(study, env: str, out: str, quick: bool, resolved_config: dict) -> None:
    from dataclasses import replace

    from ..experiments.gym_study import run_gym_study

    study = replace(study, env=env)
    run_gym_study(study.quick() if quick else study, out)
