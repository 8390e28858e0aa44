"""Live navigation: sensors in, the online estimator at real time, positions out (docs/live.md).

Data flow: sources (``sources``: replay of a log, simulated camera; ``asi``:
ZWO cameras; ``folder``: frames written by other software; ``mavlink_in``:
an autopilot's IMU and barometer) put ``events`` on one queue; ``session``
feeds them to the online estimator in time order and hands each state to
the sinks (``mavlink_out``: GPS_INPUT; ``nmea``: GGA/RMC/GST) and to the
MCAP record.
"""
