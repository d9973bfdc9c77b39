"""The live side of the operator's console: `LiveMonitor` implements the console's `Monitor` protocol
over a running `TrustMonitor`, the bridge's robots and its `Guidance`; `Retrainer` retrains the model
from new feedback off the scoring thread and swaps it in.

The console calls from its own thread while the ingest thread scores hops: every read and every change
of the monitor's state takes the monitor's lock, and what is handed out is copied.
"""
from __future__ import annotations

import logging
import threading
from pathlib import Path

import numpy as np

from trust_monitor.features import to_box_unit
from trust_monitor.monitor import TrustMonitor
from trust_monitor.operator.monitor import (Explanation, GuideOutcome, Neighbour, RobotStatus, ScoredWindow,
                                            Snapshot)

log = logging.getLogger(__name__)


class LiveMonitor:
    def __init__(self, monitor: TrustMonitor, guidance, source: str, retrainer: "Retrainer | None" = None):
        self.monitor = monitor
        self.guidance = guidance
        self.source = source  # provenance of live windows: the MCAP log being written
        self.retrainer = retrainer

    @property
    def _robots(self) -> dict:
        return self.monitor.ingest.robots

    def snapshot(self) -> Snapshot:
        m = self.monitor
        with m.lock:
            robots = tuple(RobotStatus.of(state, m.latest[s].to_json() if s in m.latest else None)
                           for s, state in sorted(list(self._robots.items())))
            return Snapshot(m.last_hop, robots, tuple(e.event() for e in m.policy.queue()),
                            tuple(dict(q) for q in m.questions.open.values()))

    def last_window(self, sysid: int) -> ScoredWindow | None:
        with self.monitor.lock:
            r = self.monitor.latest_scored.get(sysid)
        if r is None:
            return None
        return ScoredWindow(sysid, r.window[0], r.window[1], dict(r.features), r.model, self.source)

    def guide(self, sysid: int, action: str) -> GuideOutcome:
        result = self.guidance.command(sysid, action)  # the ingest thread reads the ACK meanwhile
        robot = self._robots.get(sysid)
        return GuideOutcome.of(result, robot.mode if robot is not None else None)

    def ack(self, sysid: int) -> dict | None:
        with self.monitor.lock:
            policy = self.monitor.policy
            return policy.open[sysid].event() if policy.ack(sysid) else None

    def resolve(self, sysid: int) -> dict | None:
        with self.monitor.lock:
            return self.monitor.resolve(sysid)

    def why(self, sysid: int, k: int = 3) -> Explanation | None:
        with self.monitor.lock:
            r = self.monitor.latest_scored.get(sysid)
            model = self.monitor.model
        if r is None:
            return None
        psi, levels = model.labelled_psi, model.labelled_levels
        neighbours: tuple[Neighbour, ...] = ()
        if len(psi):
            gap = np.sqrt(((to_box_unit(psi, model.features) - to_box_unit(r.psi[None], model.features)) ** 2)
                          .sum(axis=1))
            near = np.argsort(gap)[:k]
            neighbours = tuple(Neighbour(dict(zip(model.features, map(float, psi[i]))), float(levels[i]),
                                         float(gap[i]), "model training data") for i in near)
        return Explanation(sysid, r.to_json(), r.driver, neighbours)

    def question(self, qid: int) -> dict | None:
        with self.monitor.lock:
            q = self.monitor.questions.open.get(qid)
            return None if q is None else dict(q, model=self.monitor.scorer.model_id)

    def answered(self, qid: int) -> None:
        with self.monitor.lock:
            self.monitor.questions.answered(qid)

    def on_feedback(self, feedback: dict) -> None:
        if self.retrainer is not None and feedback.get("kind") in ("rating", "preference", "answer"):
            self.retrainer.request()


class Retrainer:
    """Retrains a copy of the model on its own training ratings plus the feedback store's answers, in a
    thread of its own, and swaps it into the monitor (`TrustMonitor.set_model`: the next hop's records
    name the new model). One retraining at a time; answers that come meanwhile start one more."""

    def __init__(self, monitor: TrustMonitor, store_path: Path, on_swap=None):
        self.monitor = monitor
        self.store_path = Path(store_path)
        self.on_swap = on_swap  # called with the new model's id
        self.swaps = 0
        self._wanted = threading.Event()
        self._busy = threading.Lock()
        self._base = monitor.model  # what every retraining starts from: the model `live` loaded

    def request(self) -> None:
        self._wanted.set()
        if self._busy.acquire(blocking=False):
            threading.Thread(target=self._run, name="retrain", daemon=True).start()

    def _run(self) -> None:
        try:
            while self._wanted.is_set():
                self._wanted.clear()
                self._retrain_once()
        except Exception as err:  # a failed retraining keeps the current model; say so once
            log.warning("retraining failed, keeping model %s: %s", self.monitor.scorer.model_id, err)
        finally:
            self._busy.release()
            if self._wanted.is_set():
                self.request()

    def _retrain_once(self) -> None:
        from trust_monitor.model import STLModel
        from trust_monitor.pool import model_psi
        from trust_monitor.training import read_labels

        base = self._base
        # the answers about windows of the model's own feature set (its own connection, in this
        # thread); a store with windows of another set is refused, as `train` refuses it
        labels = read_labels([self.store_path], base.feature_set)
        ratings, prefs, names = labels.ratings, labels.preferences, base.features
        if not ratings and not prefs:
            return
        model = STLModel(base.method, seed=base.seed, feature_set=base.feature_set)
        model.fit_levels(np.concatenate([base.labelled_psi, model_psi([r.window for r in ratings], names)]),
                         np.concatenate([base.labelled_levels, [r.level for r in ratings]]))
        if prefs:
            model.fit_preferences(model_psi([x.p for x in prefs], names), model_psi([x.q for x in prefs], names),
                                  [x.prefer_p for x in prefs])
        with self.monitor.lock:
            self.monitor.set_model(model)
        self.swaps += 1
        log.info("retrained on %d ratings and %d pairs of feedback (%d about the other unit left out): model %s",
                 len(ratings), len(prefs), labels.other_unit, model.version)
        if self.on_swap is not None:
            self.on_swap(model.version)
