"""An open fleet (security = "none"): what the bus's id/key check and the agent's
SeqFilter stop from a stranger on real sessions, and what only authentication stops
(test_tls.py, test_acl_enforced.py).
"""

from __future__ import annotations

import threading
import time

import pytest
import zenoh
from security_fleet import FLEET, FORGED, IDS, PREFIX, Inbox, _close, _endpoint, _raw, _state, _wait

from fleet.config import parse_config
from fleet.net.bus import KEY_MISMATCH, Bus, zenoh_config
from fleet.net.messages import Reason, SeqFilter, SeqVerdict, State, encode_state, state_key


@pytest.mark.timeout(30)
def test_open_fleet_strangers_states_are_dropped_and_counted() -> None:
    """Without authentication anyone reaching an endpoint may put on the fleet's keys.
    The bus drops States of unknown robots and States whose id is not their key's robot
    (tests/net/test_bus.py covers malformed payloads); the agent's SeqFilter drops replays
    and old States; all are counted. What is left: a forger who invents a newer seq for
    a fleet id on its own key gets through, which only authentication can stop (test 2)."""
    cfg = parse_config(FLEET)
    ep = _endpoint("tcp")
    seq_filter = SeqFilter()
    verdicts: dict[str, int] = {}
    accepted = Inbox()
    lock = threading.Lock()

    def on_state(state: State) -> None:  # what fleet.runtime.agent does with each State
        with lock:  # Zenoh threads; SeqFilter is not thread-safe (the agent locks too)
            verdict = seq_filter.check_state(state)
            verdicts[str(verdict)] = verdicts.get(str(verdict), 0) + 1
        if verdict.accepted:
            accepted.state(state)

    r1 = r2 = None
    stranger: zenoh.Session | None = None
    try:
        r1 = Bus(PREFIX, "r1", zenoh_config(cfg.zenoh, listen=(ep,), multicast_scouting=False,
                                           gossip_scouting=False)).open()
        r1.subscribe_states(on_state, IDS)
        r2 = Bus(PREFIX, "r2", zenoh_config(cfg.zenoh, connect=(ep,), multicast_scouting=False,
                                           gossip_scouting=False)).open()
        stranger = zenoh.open(_raw({"connect/endpoints": [ep]}))
        t0 = time.time_ns()
        seq = iter(range(1, 1_000_000))

        def publish() -> None:
            n = next(seq)
            r2.publish_state(_state("r2", n, t0 + 1000 * n))

        assert _wait(lambda: len(accepted.seqs("r2")) >= 3, tick=publish)
        real = accepted.of("r2")
        first, newest = real[0], real[-1]

        def put(key_id: str, state: State) -> None:
            stranger.put(state_key(PREFIX, key_id), encode_state(state))

        put("zz", _state("zz", 1))  # not a robot of the fleet: unknown_robot
        put("r3", _state("r2", newest.seq + 100))  # r2's State on r3's key: key_mismatch
        put("r2", newest)  # a replay of r2's last State: duplicate
        put("r2", first)  # a replay of an older one: old
        put("r2", _state("r2", newest.seq - 1, newest.t_ns - 1))  # an older seq: old
        put("r3", _state("r3", 1))  # sent last on the stranger's link
        assert _wait(lambda: 1 in accepted.seqs("r3"))
        assert r1.drops() == {str(Reason.UNKNOWN_ROBOT): 1, KEY_MISMATCH: 1}
        with lock:
            assert verdicts.get(str(SeqVerdict.DUPLICATE)) == 1, verdicts
            assert verdicts.get(str(SeqVerdict.OLD)) == 2, verdicts
        assert accepted.of("r2") == real
        # the limit of an open fleet: a fresh seq on r2's own key is believed
        put("r2", _state("r2", FORGED, newest.t_ns + 10**9, pos=-9.0))
        assert _wait(lambda: FORGED in accepted.seqs("r2"))
    finally:
        _close(stranger, r2, r1)
