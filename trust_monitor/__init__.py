"""The trust monitor: trust features, the STL model, active learning, feedback, escalation and views.

Public API (torch-using modules load on first use, so ``import trust_monitor`` stays light)::

    from trust_monitor import STLModel, propose_queries, rank_candidates, FeedbackStore
"""
from __future__ import annotations

import importlib

# public name -> module that defines it
_LAZY = {
    "STLModel": "trust_monitor.model",
    "ModelConfig": "trust_monitor.model",
    "PRESETS": "trust_monitor.model",
    "custom_feature_set": "trust_monitor.model",
    "propose_queries": "trust_monitor.active",
    "rank_candidates": "trust_monitor.active",
    "rank_pairs": "trust_monitor.active",
    "FeedbackStore": "trust_monitor.feedback",
    "Rating": "trust_monitor.feedback",
    "Preference": "trust_monitor.feedback",
    "WindowRef": "trust_monitor.feedback",
    "window_features": "trust_monitor.features",
    "hop_features": "trust_monitor.features",
    "TeamReference": "trust_monitor.features",
    "ROBOT_SET": "trust_monitor.features",
    "TEAM_SET": "trust_monitor.features",
    "team_features": "trust_monitor.features",
    "register_feature": "trust_monitor.features",
    "FeatureSpec": "trust_monitor.features",
    "DEFAULT_FEATURES": "trust_monitor.features",
    "FeatureSet": "trust_monitor.features",
    "ROBOT_SET": "trust_monitor.features",
    "TEAM_SET": "trust_monitor.features",
    "feature_box": "trust_monitor.features",
}

__all__ = sorted(_LAZY)


def __getattr__(name: str):
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'trust_monitor' has no attribute {name!r}")
