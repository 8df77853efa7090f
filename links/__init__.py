"""coneguard links: the transports between the app, the autopilots and the mocap.

Modules (one job each):

* ``links.frames`` — the only ENU <-> NED conversion (x_ned = y_enu, y_ned = x_enu, z_ned = -z_enu,
  yaw_ned = pi/2 - yaw_enu). Everything above the links speaks ENU.
* ``links.mavlink`` — asyncio MAVLink 2 (pymavlink as codec only). ``MavlinkLink(url)`` opens
  ``udpin://HOST:PORT`` / ``udpout://HOST:PORT[?bind=ADDR]`` / ``serial:///dev/X:BAUD``; sockets bind
  127.0.0.1 unless an address is given explicitly. ``Vehicle.on(link, sysid)`` gives a ``Vehicle``:
  ``connect``, ``wait_ready``, ``arm``, ``takeoff``, ``start_offboard``, ``send_*_setpoint*``,
  ``hold``, ``land``, ``disarm``, ``telemetry()``. Commands register their COMMAND_ACK before sending,
  retry (``COMMAND_ATTEMPTS`` × ``COMMAND_ACK_TIMEOUT_S``) and raise ``CommandDenied`` / ``LinkTimeout``.
  Malformed datagrams are counted in ``link.counters`` and dropped. Optional signing (``Signing``).
* ``links.mavsdk_backend`` — ``MavsdkVehicle(url)``: the same interface over MAVSDK 4.x (native
  binding) for PX4 users. MAVSDK re-sends the last setpoint at 20 Hz by itself.
* ``links.vehicle_link`` — the ``VehicleLink`` Protocol both backends implement, and ``Telemetry``.
* ``links.zenoh_feed`` / ``links.pose_codec`` — Zenoh sessions (``open_session``: explicit endpoints,
  multicast scouting off unless ``multicast_scouting=True``), ``PoseFeed`` (keep-latest pose per body
  from ``coneguard/mocap/*/pose`` JSON and ROS 2 PoseStamped CDR via zenoh-bridge-ros2dds, handed from
  Zenoh's threads to asyncio), ``PosePublisher``, ``StatePublisher`` (tracks and vehicle states),
  ``StateFeed``; codecs ``encode_pose_json``/``encode_pose_cdr``/``decode_pose``.
* ``links.errors`` — ``LinkTimeout(TimeoutError)``, ``CommandDenied(RuntimeError)``,
  ``LinkConfigError(ValueError)``, ``LinkClosed``, ``PayloadError(ValueError)``.
"""
