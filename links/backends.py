"""Open a vehicle with the backend a config names: coneguard's asyncio MAVLink or MAVSDK.

Kept apart from :mod:`links.vehicle_link` (the contract both backends implement) so that the contract
imports neither backend.
"""

from __future__ import annotations

from typing import Any

from links.errors import LinkConfigError
from links.vehicle_link import VehicleLink

BACKENDS = ("mavlink", "mavsdk")


async def connect_vehicle(backend: str, url: str, sysid: int = 1, **kwargs: Any) -> VehicleLink:
    """Open a vehicle with the backend named in the config and wait for its first heartbeat.

    ``backend="mavlink"``: a :class:`links.mavlink.Vehicle` on a link of its own (``kwargs`` go to
    ``MavlinkLink``: ``signing``, ``bind``, ``sysid``/``compid`` of ours are ``gcs_sysid``/``gcs_compid``).
    ``backend="mavsdk"``: a :class:`links.mavsdk_backend.MavsdkVehicle` (PX4 only, no signing).
    ``await v.close()`` releases everything. To put several vehicles on one MAVLink link, create a
    ``MavlinkLink`` and call ``links.mavlink.Vehicle.on(link, sysid)`` instead.
    """
    if backend == "mavlink":
        from links.mavlink.vehicle import connect_vehicle as mavlink_connect

        link_kwargs = dict(kwargs)
        if "gcs_sysid" in link_kwargs:
            link_kwargs["sysid"] = link_kwargs.pop("gcs_sysid")
        if "gcs_compid" in link_kwargs:
            link_kwargs["compid"] = link_kwargs.pop("gcs_compid")
        return await mavlink_connect(url, sysid, **link_kwargs)
    if backend == "mavsdk":
        from links.mavsdk_backend import MavsdkVehicle

        if "signing" in kwargs and kwargs["signing"] is not None:
            raise LinkConfigError("backend 'mavsdk' does not support MAVLink signing here; use backend 'mavlink'")
        v = MavsdkVehicle(url)
        await v.connect(**{k: kwargs[k] for k in ("timeout_s",) if k in kwargs})
        if v.system_id != sysid:
            await v.close()
            raise LinkConfigError(f"MAVSDK found system id {v.system_id} on {url}, the config says {sysid}")
        return v
    raise LinkConfigError(f"vehicle backend {backend!r} is invalid; allowed: {', '.join(BACKENDS)}")
