"""The in-process emulator behind ``link = "sitl"`` vehicles (`coneguard demo`, `coneguard run`, the tests).

:func:`emulated_mission` starts ``sitl.emulator.Emulator`` with one emulated autopilot per sitl
vehicle of a mission (its kind and flavour, spawned at its initial pose, listening on an ephemeral
UDP port on 127.0.0.1) and the Zenoh mocap emulator (``sitl.mocap.MocapPublisher``) publishing the
scripted obstacles and the vehicle bodies on a free loopback TCP port. It yields the links
(``links.mavlink`` or MAVSDK, unconnected) and a copy of the mission whose ``[zenoh]`` connects to
that mocap: real UDP and real Zenoh, nothing mocked.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, AsyncIterator, Mapping

from mission.config import MissionConfig, VehicleConfig


@dataclass
class EmulatedMission:
    """What :func:`emulated_mission` yields."""

    cfg: MissionConfig               # the mission, [zenoh] pointed at the in-process mocap
    emulator: Any                    # sitl.emulator.Emulator
    mocap: Any                       # sitl.mocap.MocapPublisher
    zenoh_endpoint: str              # tcp/127.0.0.1:PORT the mocap listens on
    links: dict[str, Any] = field(default_factory=dict)  # vehicle name -> unconnected VehicleLink

    def sim(self, name: str) -> Any:
        """The physics (sitl.vehicle.SimVehicle) of a vehicle, by mission vehicle name."""
        return self.emulator.vehicle(self.vehicle_body(name)).sim

    def vehicle(self, name: str) -> Any:
        return self.emulator.vehicle(self.vehicle_body(name))

    def vehicle_body(self, name: str) -> str:
        return self.cfg.vehicle(name).body


def sim_params(v: VehicleConfig, seed: int, physics_rate_hz: float, overrides: Mapping[str, Any] | None = None) -> Any:
    """The emulator physics of a mission vehicle: its limits, geometry, disturbance and noise."""
    from sitl.vehicle import SimVehicleParams

    lim = v.limits
    kw: dict[str, Any] = dict(kind=v.kind, physics_rate_hz=physics_rate_hz, seed=seed,
                              d_bar=float(v.disturbance.d_bar or 0.0),
                              noise_p_std_m=v.disturbance.position_noise_std_m,
                              noise_v_std_mps=v.disturbance.velocity_noise_std_mps)
    if v.kind == "ackermann":
        kw.update(l_f_m=v.geometry.l_f_m, l_r_m=v.geometry.l_r_m, v_max_mps=lim.v_max_mps,
                  accel_max_mps2=lim.accel_max_mps2, steer_max_rad=lim.steer_max_rad,
                  steer_rate_max_radps=lim.steer_rate_max_radps)
    elif v.kind == "diffdrive":
        kw.update(v_max_mps=lim.v_max_mps, accel_max_mps2=lim.accel_max_mps2,
                  yaw_rate_max_radps=lim.yaw_rate_max_radps, wheel_speed_max_mps=max(lim.v_max_mps, 0.26))
    else:
        kw.update(v_max_mps=max(lim.v_max_mps, 1.0), accel_max_mps2=max(lim.accel_max_mps2, 2.0))
    kw.update(overrides or {})
    return SimVehicleParams(**kw)


def spawn_pose(v: VehicleConfig) -> tuple[tuple[float, float, float], float]:
    """Where a vehicle starts: its initial pose, or on its reference at t = 0 (heading along it), at rest."""
    x0 = v.initial_state()
    model = v.make_model()
    p = model.position(x0)
    yaw = float(model.heading(x0))
    return (float(p[0]), float(p[1]), 0.0), yaw


@contextlib.asynccontextmanager
async def emulated_mission(
    cfg: MissionConfig,
    *,
    vehicles: list[str] | None = None,
    physics_rate_hz: float = 200.0,
    event_log: str | Path | None = None,
    mocap_format: str = "json",
    sim_overrides: Mapping[str, Mapping[str, Any]] | None = None,
    vehicle_params: Mapping[str, Mapping[str, float]] | None = None,
    extras: list[Any] | None = None,
) -> AsyncIterator[EmulatedMission]:
    """Run the emulator for the ``sitl`` vehicles of ``cfg`` (or the named ``vehicles``) and its mocap.

    ``sim_overrides``: vehicle name -> SimVehicleParams fields; ``vehicle_params``: vehicle name ->
    autopilot parameters (e.g. ``{"COM_OF_LOSS_T": 0.5}``); ``extras`` more emulator extras.
    """
    from links.mavlink import MavlinkLink, Vehicle
    from mission.app import mavlink_options
    from sitl.emulator import Emulator, VehicleSpec
    from sitl.mocap import MocapObstacle, MocapPublisher, MocapSettings

    chosen = [v for v in cfg.vehicles if (v.link == "sitl" if vehicles is None else v.name in vehicles)]
    if not chosen:
        raise ValueError(f"{cfg.source}: no vehicle with link = 'sitl' to emulate")
    specs = []
    used = {v.system_id for v in chosen if v.system_id}
    next_id = 1
    for i, v in enumerate(chosen):
        sysid = v.system_id
        if not sysid:
            while next_id in used:
                next_id += 1
            sysid = next_id
            used.add(sysid)
        p0, yaw0 = spawn_pose(v)
        specs.append(VehicleSpec(kind=v.kind, autopilot=v.autopilot, instance=i, system_id=sysid, name=v.body,  # type: ignore[arg-type]
                                 link="listen", port=0, p_enu_m=p0, yaw_enu_rad=yaw0,
                                 params=dict((vehicle_params or {}).get(v.name, {})),
                                 signing_key=bytes.fromhex(v.signing.load_key_hex()) if v.signing is not None else None,
                                 sim_params=sim_params(v, cfg.run.seed + i, max(physics_rate_hz, 200.0),
                                                       (sim_overrides or {}).get(v.name))))
    m = cfg.mocap
    # port 0: the mocap binds a free port itself (a port picked here and bound later could be taken meanwhile)
    settings = MocapSettings(listen=("tcp/127.0.0.1:0",), rate_hz=m.rate_hz, noise_std_m=m.position_noise_std_m,
                             dropout=m.dropout, fmt=mocap_format, seed=cfg.run.seed)  # type: ignore[arg-type]
    obstacles = [MocapObstacle(o.name, o.radius_m, o.make_motion()) for o in cfg.obstacles if o.source == "scripted"]
    mocap = MocapPublisher(settings, obstacles, vehicle_radii={v.body: v.radius_m for v in chosen if v.radius_m > 0})
    sysids = {v.name: sp.sysid for v, sp in zip(chosen, specs)}
    new_vehicles = tuple(dataclasses.replace(v, system_id=sysids[v.name]) if v.name in sysids else v
                         for v in cfg.vehicles)
    async with Emulator(specs, physics_rate_hz=physics_rate_hz, extras=[mocap, *(extras or [])],
                        event_log=event_log) as emu:
        await mocap.started.wait()
        endpoint = mocap.settings.listen[0]  # the port it bound
        # the app connects to the mocap; its own listen endpoints (if any) stay, so other publishers can reach it
        zcfg = dataclasses.replace(cfg.zenoh, connect=(endpoint,), mode="peer", multicast_scouting=False)
        cfg2 = dataclasses.replace(cfg, zenoh=zcfg, vehicles=new_vehicles)
        links: dict[str, Any] = {}
        for v, ev in zip(chosen, emu.vehicles):
            v2 = cfg2.vehicle(v.name)
            if v2.backend == "mavsdk":
                from links.mavsdk_backend import MavsdkVehicle

                links[v.name] = MavsdkVehicle(ev.client_url)
            else:
                link = await MavlinkLink(ev.client_url, **mavlink_options(v2)).open()
                veh = Vehicle.on(link, ev.system_id)
                veh.owns_link = True
                links[v.name] = veh
        try:
            yield EmulatedMission(cfg2, emu, mocap, endpoint, links)
        finally:
            for link in links.values():
                with contextlib.suppress(Exception):
                    await link.close()


def truth_clearance(em: EmulatedMission, name: str, t_s: float | None = None) -> float:
    """Ground-truth clearance of a vehicle to every scripted obstacle and other vehicle now (m)."""
    import numpy as np

    v = em.cfg.vehicle(name)
    sim = em.sim(name)
    p = np.asarray(sim.p_enu_m[:2], float)
    t = em.emulator.t_s if t_s is None else t_s
    best = math.inf
    for o in em.cfg.obstacles:
        if o.source != "scripted":
            continue
        po, _, _ = o.make_motion().state(t)
        best = min(best, float(np.linalg.norm(np.asarray(po)[:2] - p)) - (o.radius_m + v.radius_m))
    if em.cfg.app.fleet_obstacles:
        for w in em.cfg.vehicles:
            if w.name == name or w.link != "sitl":
                continue
            pw = np.asarray(em.sim(w.name).p_enu_m[:2], float)
            best = min(best, float(np.linalg.norm(pw - p)) - (w.radius_m + v.radius_m))
    return best
