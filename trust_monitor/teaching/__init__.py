"""The teaching loop behind `trust-monitor study`: flights with chosen behaviour, questions, training.

- ``flights``: fly the fake SITL with per-vehicle behaviour parameters set over MAVLink, recorded to
  MCAP, and collect each robot's settled windows;
- ``calibration``: the mapping between behaviour parameters and realised features, fitted from the
  windows flown so far (monotone, per feature) and inverted to turn a feature target into parameters;
- ``answerers``: who answers: a simulated operator, an object from a Python file, or a person;
- ``loop``: the study itself (random flights, held-out questions, active rounds, the stopping rule);
- ``report``: `report.md`.
"""
