"""The gateway's rate limiting on its own (no broker: a recording publish function and a simulated
clock): 10,000 agents whose state changes every second must not flood the broker."""

from __future__ import annotations

import time
from collections import Counter, defaultdict

import pytest

from tclfleet.gateway.outbox import AGENT, CONTROL, DISCOVERY, Outbox

pytestmark = pytest.mark.offline


def run(n_agents: int, budget: float, interval: float, seconds: float, tick: float = 0.1):
    counters: Counter[str] = Counter()
    box = Outbox(budget, lambda k, n: counters.update({k: n}))
    sent: list[tuple[float, str]] = []
    now = [1000.0]
    step = [0]
    box._t = now[0]

    def publish(topic, payload, retain, cls):
        sent.append((now[0], topic, step[0]))
        return True

    for i in range(n_agents):
        box.offer(f"ha/climate/a{i}/config", b"{}", True, DISCOVERY)
        box.offer(f"ha/sensor/a{i}_power/config", b"{}", True, DISCOVERY)
        box.offer(f"fl/agent/a{i}/availability", b"online", True, CONTROL)
    steps = int(seconds / tick)
    cpu = time.process_time()
    for k in range(steps):
        step[0] = k
        now[0] = 1000.0 + (k + 1) * tick
        if k % int(1 / tick) == 0:       # every agent reports a new temperature every second
            for i in range(n_agents):
                box.offer(f"fl/agent/a{i}/state", f"{k}".encode(), True, AGENT, interval)
        box.flush(publish, now[0])
    return sent, counters, time.process_time() - cpu, box


def test_ten_thousand_agents_stay_within_the_budget_and_every_agent_gets_its_turn():
    n, budget, interval, seconds = 10_000, 500.0, 5.0, 120.0
    sent, counters, cpu, box = run(n, budget, interval, seconds)
    per_second = Counter(k // 10 for _, _, k in sent)      # 10 ticks of 0.1 s
    # a token bucket: the first second may add its one-second burst, every later one the budget
    assert per_second[0] <= 2 * budget
    assert max(v for sec, v in per_second.items() if sec > 0) <= budget + 1
    assert len(sent) <= budget * seconds + budget
    # discovery and availability first, then states
    first_state = next(i for i, (_, tp, _) in enumerate(sent) if tp.endswith("/state"))
    assert first_state == 3 * n
    times = defaultdict(list)
    for t, tp, _ in sent:
        if tp.endswith("/state"):
            times[tp].append(t)
    assert len(times) == n                                    # nobody starves
    gaps = [b - a for ts in times.values() for a, b in zip(ts, ts[1:])]
    assert min(gaps) >= interval - 1e-9                       # the per-agent interval holds
    # round robin: with 10,000 agents at 500 msg/s an agent's turn comes every ~20 s
    assert max(gaps) <= n / budget * 1.2 + interval
    assert counters["mqtt_coalesced"] > 0.9 * (n * seconds - len(times) - len(gaps))
    print(f"\n10,000 agents, 1 state change per agent per second, budget {budget:g}/s, interval {interval:g} s, "
          f"{seconds:g} s: {len(sent)} messages ({len(sent) / seconds:.0f}/s), "
          f"{sum(len(v) for v in times.values())} states, coalesced {counters['mqtt_coalesced']}, "
          f"held by budget {counters['mqtt_held_budget']}, held by interval {counters['mqtt_held_interval']}, "
          f"mean state gap {sum(gaps) / len(gaps):.1f} s, outbox CPU {cpu:.2f} s ({cpu / seconds * 100:.1f} % of a core)")


def test_unchanged_state_is_not_sent_and_a_resync_sends_every_retained_topic_again():
    counters: Counter[str] = Counter()
    box = Outbox(1000.0, lambda k, n: counters.update({k: n}))
    sent: list[str] = []
    pub = lambda topic, payload, retain, cls: sent.append(topic) or True  # noqa: E731
    box.offer("s", b"1", True, AGENT)
    box.offer("r", b"x", False, CONTROL)
    box.flush(pub)
    box.offer("s", b"1", True, AGENT)          # the same again: a delta of nothing
    box.flush(pub)
    assert sent == ["r", "s"] and counters["mqtt_unchanged"] == 1
    box.offer("s", b"2", True, AGENT)
    box.offer("s", b"1", True, AGENT)          # changed and changed back before it went out
    box.flush(pub)
    assert sent == ["r", "s"] and counters["mqtt_coalesced"] == 1
    box.resync()                                 # after a reconnect: retained topics only
    box.flush(pub)
    assert sent == ["r", "s", "s"]


def test_a_disconnected_publish_keeps_the_message_due():
    box = Outbox(1000.0, lambda k, n: None)
    up = [False]
    sent: list[str] = []

    def pub(topic, payload, retain, cls):
        if up[0]:
            sent.append(topic)
        return up[0]
    box.offer("a", b"1")
    box.flush(pub)
    assert sent == [] and box.pending() == 1
    up[0] = True
    box.flush(pub)
    assert sent == ["a"] and box.pending() == 0
