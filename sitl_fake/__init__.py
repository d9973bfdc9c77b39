"""A fake SITL: a team of kinematic multirotors that speak real MAVLink over UDP (PX4 port layout).

    from sitl_fake import SitlConfig, FakeSitl
    with FakeSitl(SitlConfig(vehicles=6, speedup=10.0, gcs_port=14550, bind_gcs=0, bind_api=0)) as sitl:
        sitl.bound_ports, sitl.sim_time, sitl.vehicle(1), sitl.counters
"""
from sitl_fake.config import SitlConfig
from sitl_fake.counters import Counters
from sitl_fake.faults import FaultSpec
from sitl_fake.scenario import Scenario, ScenarioError
from sitl_fake.sim import FakeSitl
from sitl_fake.vehicle import VehicleView

__all__ = ["SitlConfig", "FakeSitl", "Counters", "FaultSpec", "Scenario", "ScenarioError", "VehicleView"]
