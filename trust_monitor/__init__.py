"""The trust monitor: trust features, the STL model, active learning, feedback, escalation and views."""
