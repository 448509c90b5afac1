"""Distributed averaging of the switching frequency over lossy links — pure state machines.

Two algorithms, both driven by the agent's gossip timer and fed by validated gossip frames:

* :class:`RatioConsensus` — ratio consensus with **running sums** (C. N. Hadjicostis,
  A. D. Domínguez-García, N. H. Vaidya, "Resilient average consensus in the presence of
  heterogeneous packet dropping links", IEEE TAC 61(6), 2016, doi:10.1109/TAC.2015.2471695).
  Node ``i`` holds a numerator ``y_i`` (starts at its natural frequency ``f_i``) and a
  denominator ``z_i`` (starts at 1). Each round it keeps ``1/(D_i+1)`` of both and *adds* the
  other shares to running sums ``σ_i, τ_i`` that it broadcasts; receiver ``j`` remembers the last
  sums ``ρ_ji`` it absorbed from ``i`` and adds the difference. A lost frame only postpones mass:
  the next frame that gets through carries everything sent since. Hence ``Σ_i y_i`` plus the mass
  in flight is invariant and ``y_i / z_i → (1/N) Σ f_i`` **exactly**, despite drops, bounded
  delays, reordering (older sequence numbers are ignored) and duplication (the difference of a
  duplicate is zero).
* :class:`LaplaceConsensus` — the paper's eq. (10) discretised at the gossip period,
  ``f_i ← f_i + ε Σ_{j heard this round} (f_j − f_i)``. Under loss the update is no longer
  symmetric, ``Σ f`` drifts and the fleet agrees on a biased value — kept as an option to show it.

Membership (churn). Both run in *rounds*: a round is a fresh start (``y = f_i, z = 1``, all sums
zero) and frames of different rounds never mix. An agent whose live neighbour set changes (a
neighbour's liveliness token vanished — SIGKILL — or appeared — join — or its neighbour list was
changed) starts round ``r + 1``; a frame of a higher round makes its receiver jump to that round
before absorbing it, so a restart floods the fleet within a graph diameter of gossip periods.
The mass a dead agent held (or had in flight) is therefore *discarded* with its round, and the
survivors re-converge to the exact mean of the live set. Within a round the out-degree
``D_i`` is fixed, which is what mass conservation needs.
"""

from __future__ import annotations

import time
from typing import Any

RATIO, LAPLACE = "ratio", "laplace"
DRIFT_MAX_STEPS = 3        # a frame carrying more steps than this is a catch-up: judged by the band only
GAP_PERIODS = 10           # a frame after a silence this long disturbs the round (no drift judgement for a while)
SPREAD_TOL = 0.25          # a value's change joins at most this share of drift_tol of the estimate per round


class RatioConsensus:
    """Ratio consensus with running sums (HDV 2016, Algorithm 1 with broadcast running sums).

    Parameters
    ----------
    value : float
        This agent's initial value (its natural switching frequency, Hz).
    """

    algorithm = RATIO

    def __init__(self, value: float, round_: int = 0, extra: list[float] | None = None) -> None:
        self.value = float(value)
        # extra values averaged alongside with the same denominator z (regulation totals); they
        # may change at any time: inject() adds the change to this agent's mass, so the fleet
        # tracks the mean of the *current* values (running sums conserve whatever is injected)
        self.extra = [float(x) for x in extra] if extra else []
        self.w_ignored = 0
        # plausible frequency band (Hz) of what a neighbour may add: every increment of its running
        # sums carries mass at the ratio Δσ/Δτ of its own estimates, which for honest agents lies
        # in the hull of the fleet's frequencies; ``None``: no check
        self.band: tuple[float, float] | None = None
        # [consensus.defences] (edge_agent.defences), set by the agent: the screen judging each
        # sender, the anchors of the judged components (-1: the frequency; k: extra[k]) and the
        # largest mass a frame may add per step (the signed fleet size)
        self.screen: Any = None
        self.anchors: dict[int, float] = {}
        self.mass_cap: float | None = None
        self.heard: dict[str, float] = {}     # sender -> wall time of its last frame kept
        self.restart(round_)

    def restart(self, round_: int) -> None:
        """Enter round ``round_`` afresh: own mass only, no sums sent or absorbed."""
        self.round = int(round_)
        self.y, self.z = self.value, 1.0
        self.pending = 0.0     # the part of set_value's changes not yet joined to y (set_value)
        self.sigma = self.tau = 0.0
        self.yw = list(self.extra)
        self.sw = [0.0] * len(self.extra)
        self.seq = 0
        self.rho: dict[str, tuple] = {}    # last absorbed (seq, σ, τ, σw) per sender
        self.inbox: dict[str, tuple] = {}  # newest received, not yet absorbed
        self.undisturbed_at = time.time()   # the round is judged against the anchors from here + settle

    def inject(self, values: list[float]) -> None:
        """Replace this agent's extra values: their change joins its own mass."""
        if len(values) != len(self.extra):
            self.extra = [float(x) for x in values]
            self.restart(self.round + 1)   # a new vector shape is a new round
            return
        for i, (new, old) in enumerate(zip(values, self.extra)):
            self.yw[i] += float(new) - old
        self.extra = [float(x) for x in values]

    def set_value(self, value: float, spread: bool = True) -> None:
        """This agent's value moved (its natural frequency under the weather): the change joins its
        own mass, as :meth:`inject` does for the extra values. Σ y plus the mass in flight (and
        not yet injected) then equals Σ of the *current* values, so the fleet tracks their mean
        (dynamic average consensus, Zhu & Martínez 2010); a restart starts from the new value.

        With a :attr:`screen` the change joins over the next rounds, at most
        :data:`SPREAD_TOL` × ``drift_tol`` of the estimate per round (:meth:`step`): a step of
        the weather then never moves this agent's increments far enough from its neighbours' to
        be judged a drift (:mod:`edge_agent.defences`); ``spread=False`` joins it at once (an
        agent setting its first value before it gossips)."""
        value = float(value)
        if self.screen is None or not spread:
            self.y += value - self.value
        else:
            self.pending += value - self.value
        self.value = value

    def receive(self, src: str, round_: int, seq: int, y: float, z: float, w: list[float] | None = None,
                now: float | None = None) -> str | None:
        """Store a validated frame; returns a drop reason (``None`` if kept).

        A frame of a later round restarts this agent in that round first (returns ``None`` and
        sets :attr:`restarted`). ``w``: the sender's running sums of the extra values. With a
        :attr:`screen` (``[consensus.defences]``) the frame is also held to the bounds of
        :mod:`edge_agent.defences`; the reasons of those are in ``edge_agent.defences.VIOLATIONS``."""
        self.restarted = False
        if round_ < self.round:
            return "stale_round"
        sc = self.screen
        if sc is not None:
            now = time.time() if now is None else now
            if not sc.round_ok(round_, now):
                return "round_future"
            if not sc.seq_ok(round_, seq, now):
                return "seq_future"
        if w is not None and len(w) != len(self.extra):
            self.w_ignored += 1   # not the same totals vector: its mass cannot be absorbed, the rest can
            w = None
        # a frame of a later round will restart this agent in it (below): nothing of this round counts
        prev = (self.inbox.get(src) or self.rho.get(src)) if round_ == self.round else None
        if prev is not None:
            if seq <= prev[0]:
                return "stale_seq"   # duplicate or overtaken by a newer frame (reordering)
            if y < prev[1] or z < prev[2]:
                return "non_monotone"   # running sums never decrease within a round
        if self.band is not None and not self._plausible(prev, y, z):
            return "implausible"    # checked before a restart: such a frame cannot even move the round
        if sc is not None:
            reason = self._screened(src, prev, round_, seq, y, z, w, now)
            if reason is not None:
                return reason
        if round_ > self.round:
            if sc is not None and not sc.adopt(src, now, now >= self.undisturbed_at + sc.settle_s):
                return "round_budget"
            self.restart(round_)
            self.restarted = True
        self.inbox[src] = (seq, y, z, w)
        return None

    def _screened(self, src: str, prev: tuple | None, round_: int, seq: int, y: float, z: float,
                  w: list[float] | None, now: float) -> str | None:
        """The mass and drift bounds of :mod:`edge_agent.defences` (``None``: the frame passes)."""
        sc = self.screen
        q0, s0, t0 = (prev[0], prev[1], prev[2]) if prev is not None else (0, 0.0, 0.0)
        dq, dz = seq - q0, z - t0
        if self.mass_cap is not None and dz > self.mass_cap * dq:
            return "mass_bound"
        last, last_q = self.heard.get(src, (None, 0))
        self.heard[src] = (now, seq)
        if last is not None and now - last > GAP_PERIODS * sc.period:
            # back after a silence (a partition healed): its catch-up legitimately differs
            self.undisturbed_at = max(self.undisturbed_at, now)
            return None
        # steps since the sender's last frame *seen* (a frame refused for drift does not make the
        # next one a catch-up that escapes the judgement)
        seen_dq = seq - last_q if round_ == self.round else dq
        if (round_ != self.round or prev is None or seen_dq > DRIFT_MAX_STEPS or not dz > 0 or not self.anchors
                or now < self.undisturbed_at + sc.settle_s or not self.z > 0):
            return None
        tol = sc.cfg.drift_tol
        for k, a in self.anchors.items():
            if k < 0:
                ratio, own = (y - s0) / dz, self.y / self.z
            elif w is not None and prev[3] is not None and k < len(w):
                ratio, own = (w[k] - prev[3][k]) / dz, self.yw[k] / self.z
            else:
                continue
            if sc.drifts(ratio, own, a, tol):
                return "drift"
        return None

    def _plausible(self, prev: tuple | None, y: float, z: float) -> bool:
        """Does the mass this frame adds (``Δσ / Δτ`` over ``prev``, the sender's last frame of
        this round) lie in :attr:`band`?"""
        dy, dz = (y - prev[1], z - prev[2]) if prev is not None else (y, z)
        if not dz > 0:
            return not dy > 0          # numerator mass without denominator mass: any ratio at all
        lo, hi = self.band
        return lo * dz <= dy <= hi * dz

    def step(self, degree: int) -> tuple[int, float, float]:
        """One gossip round: absorb what arrived, keep one share, add ``degree`` shares to the sums.

        Returns ``(seq, σ, τ)`` to broadcast to the ``degree`` live neighbours; the extra values'
        running sums to send with them are :attr:`sw` (empty when there are none)."""
        k = len(self.extra)
        for src, (q, s, t, w) in self.inbox.items():
            prev = self.rho.get(src)
            s0, t0, w0 = (prev[1], prev[2], prev[3]) if prev else (0.0, 0.0, None)
            self.y += s - s0
            self.z += t - t0
            if w is None:
                w = w0      # no extra sums in this frame: nothing of them to absorb yet
            elif k:
                base = w0 if w0 is not None else [0.0] * k
                yw = self.yw
                for i in range(k):
                    yw[i] += w[i] - base[i]
            self.rho[src] = (q, s, t, w)
        self.inbox.clear()
        if self.pending:
            cap = SPREAD_TOL * self.screen.cfg.drift_tol * abs(self.y) if self.screen is not None else abs(self.pending)
            take = max(-cap, min(cap, self.pending))
            self.y += take
            self.pending -= take
        share = 1.0 / (degree + 1)
        ys, zs = self.y * share, self.z * share
        self.sigma += ys
        self.tau += zs
        self.y, self.z = ys, zs
        self.seq += 1
        yw, sw = self.yw, self.sw
        for i in range(k):
            part = yw[i] * share
            sw[i] += part
            yw[i] = part
        return self.seq, self.sigma, self.tau

    @property
    def extra_estimate(self) -> list[float]:
        """``yw / z``: this agent's estimate of the live-set mean of each extra value."""
        if not self.z > 0:
            return list(self.extra)
        return [v / self.z for v in self.yw]

    @property
    def estimate(self) -> float:
        """``y / z``: this agent's estimate of the live-set mean, Hz (``f_i`` if undefined)."""
        e = self.y / self.z if self.z > 0 else self.value
        return e if e == e and e > 0 else self.value

    def forget(self, src: str) -> None:
        self.inbox.pop(src, None)
        self.rho.pop(src, None)
        self.heard.pop(src, None)


class ValueGossip:
    """What value-gossip consensus objects share (Laplace, W-MSR): the frequency ``f`` is both the
    estimate and the gossiped value (``y = f``, ``z = 1``); a non-finite or non-positive ``f``
    falls back to the natural value. Each round's step absorbs the ``inbox`` (the newest value of
    each neighbour heard since the last step); ``last`` holds each neighbour's newest accepted
    frame as the key that judges staleness (subclasses say which: its ``seq``, or ``(round, seq)``)."""

    f: float
    value: float
    seq: int
    inbox: dict[str, float]
    last: dict[str, Any]
    restarted = False

    def _new_round(self) -> None:
        """Forget the round's frames: sequence numbers start again, nothing heard yet."""
        self.seq = 0
        self.last = {}
        self.inbox = {}

    def _hear(self, src: str, key: Any, never: Any, y: float) -> str | None:
        """Keep ``y`` from ``src`` unless its staleness ``key`` is not above the last one accepted
        from ``src`` (``never`` before any): ``"stale_seq"`` then."""
        if key <= self.last.get(src, never):
            return "stale_seq"
        self.last[src] = key
        self.inbox[src] = y
        return None

    def _sent(self) -> tuple[int, float, float]:
        """End a step: the inbox is absorbed; the frame to gossip, ``(seq, y = f, z = 1)``."""
        self.inbox.clear()
        self.seq += 1
        return self.seq, self.f, 1.0

    def forget(self, src: str) -> None:
        self.inbox.pop(src, None)
        self.last.pop(src, None)

    @property
    def estimate(self) -> float:
        f = self.f
        return f if f == f and f > 0 else self.value

    @property
    def y(self) -> float:
        return self.f

    @property
    def z(self) -> float:
        return 1.0


class LaplaceConsensus(ValueGossip):
    """Plain Laplacian averaging, eq. (10), one explicit step per gossip round (biased under loss).

    ``ε`` (``step``) must be below ``1/D_max`` for stability; ``ε = W · gossip period`` maps it to
    the paper's ``W``."""

    algorithm = LAPLACE

    def __init__(self, value: float, step: float, round_: int = 0) -> None:
        self.value = float(value)
        self.eps = float(step)
        self.restart(round_)

    def restart(self, round_: int) -> None:
        self.round = int(round_)
        self.f = self.value
        self._new_round()

    def set_value(self, value: float, spread: bool = True) -> None:
        """This agent's value moved: ``f`` moves by the same amount (the symmetric exchange of
        eq. (10) keeps Σ f = Σ of the current values, loss aside); a restart starts from it."""
        value = float(value)
        self.f += value - self.value
        self.value = value

    def receive(self, src: str, round_: int, seq: int, y: float, z: float) -> str | None:
        self.restarted = False
        if round_ < self.round:
            return "stale_round"
        if round_ > self.round:
            self.restart(round_)
            self.restarted = True
        return self._hear(src, seq, 0, y)       # within a round: per-sender seq

    def step(self, degree: int) -> tuple[int, float, float]:
        """``f ← f + ε Σ (f_j − f)`` over the neighbours heard since the last round."""
        f = self.f
        self.f = f + self.eps * sum(fj - f for fj in self.inbox.values())
        return self._sent()
