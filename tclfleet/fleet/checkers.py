"""The checkers: each reads the recorded history of a fleet run (:func:`tclfleet.fleet.history.load_history`)
and returns a :class:`~tclfleet.fleet.verdict.Verdict`, in pure code; the plots are drawn after
judging (:mod:`tclfleet.fleet.plots`). Each judges the limits of ``[checkers]`` that carry its name:

=================  ==========================================  =========================================
checker            limits (``[checkers]``)                     judged by
=================  ==========================================  =========================================
``consensus``      ``consensus_eps``, ``converge_within_s``    :func:`~tclfleet.fleet.consensuscheck.check_consensus`
``desync``         ``settle_s``, ``desync_margin_pct``         :func:`~tclfleet.fleet.powercheck.check_desync`
``comfort``        ``comfort_dm_per_h_max``                    :func:`~tclfleet.fleet.powercheck.check_comfort`
``regulation``     ``regulation_min_composite``,               :func:`~tclfleet.fleet.powercheck.check_regulation`
                   ``regulation_settle_s``
``command_safety`` (every forged and replayed command)         :func:`~tclfleet.fleet.framecheck.check_command_safety`
``liveness``       ``liveness_gap_s``                          :func:`~tclfleet.fleet.framecheck.check_liveness`
``accounting``     ``accounting_slack``                        :func:`~tclfleet.fleet.framecheck.check_accounting`
``byzantine``      ``byzantine_*``                             :func:`~tclfleet.fleet.byzcheck.check_byzantine`
``lockout``        (the law's lock-outs; device fleets only)   :func:`~tclfleet.fleet.devicecheck.check_lockout`
=================  ==========================================  =========================================

A device fleet's (``[fleet] io = "mock_devices"``) comfort is judged on its rooms' true temperatures
too (:func:`tclfleet.fleet.devicecheck.check_comfort`).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from .byzcheck import check_byzantine
from .consensuscheck import check_consensus
from .devicecheck import check_comfort, check_lockout
from .framecheck import check_accounting, check_command_safety, check_liveness
from .history import Run, load_history
from .powercheck import check_desync, check_regulation
from .scenario import FleetScenario
from .verdict import Verdict

# every checker by the name ``[checkers] enabled`` gives it (command_safety also takes the valid α)
CHECKERS: dict[str, Callable[..., Verdict]] = {
    "consensus": check_consensus, "desync": check_desync, "comfort": check_comfort,
    "command_safety": check_command_safety, "liveness": check_liveness, "accounting": check_accounting,
    "regulation": check_regulation, "byzantine": check_byzantine, "lockout": check_lockout,
}


def judge(run: Run, sc: FleetScenario, valid_alphas: list[float] | None = None,
          progress: bool = True) -> list[Verdict]:
    """Every enabled checker on ``run``, in order; ``valid_alphas``: the α of every valid command
    (default: those the history's commands carry); ``progress``: a bar on stderr (terminal only),
    one step per checker, named as it runs."""
    from tclfleet.progress import bar

    if valid_alphas is None:
        valid_alphas = sorted({e["detail"]["alpha"] for e in run.events_of("command")})
    verdicts = []
    with bar(len(sc.checkers.enabled), "checkers", unit="checker", enabled=progress, leave=False) as pb:
        for name in sc.checkers.enabled:
            pb.set_postfix_str(name)
            if name == "command_safety":
                verdicts.append(check_command_safety(run, sc, valid_alphas))
            else:
                verdicts.append(CHECKERS[name](run, sc))
            pb.update(1)
    return verdicts


def run_checkers(db: Path, sc: FleetScenario, valid_alphas: list[float] | None = None,
                 progress: bool = True) -> list[Verdict]:
    """Judge the history ``db`` (:func:`judge`), then draw each verdict's plot beside it."""
    from tclfleet.progress import bar

    from .plots import draw_plots, plotted

    run = load_history(db, sc)
    verdicts = judge(run, sc, valid_alphas, progress)
    with bar(len(plotted(verdicts)), "plots", unit="plot", enabled=progress, leave=False) as pb:
        draw_plots(verdicts, run, sc, Path(db).parent, on_plot=lambda v: pb.update(1))
    return verdicts
