"""The simulated world shared by ``coneguard simulate``, the perfect-autopilot backend and the emulator.

``sim.physics``: RK4 integration of the true native models under a zero-order-hold input, the matched
disturbance d(t) with ||d||_inf <= d_bar and sensor noise. ``sim.scripted``: the true motion of the
scripted obstacles (Assumption ``ass:obstacle_motion`` of the paper, plus waypoints and static).
No I/O, no clock: functions of time and state only.
"""
