"""Fleet harness: spawn real agents, hit them with faults on a schedule, judge the outcome.

Structured like Jepsen: a *workload* (fleet + scenario, :mod:`.scenario`), a *nemesis* (faults on
a schedule, :mod:`.nemesis`), a recorded *history* (:mod:`.history`, SQLite) and *checkers*
(:mod:`.checkers`) that judge it and draw it (:mod:`.report`).
"""
