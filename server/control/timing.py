"""The lab's nominal sampling times, s (thesis sections 3.3 and 7.2).

``LOOP_PERIOD`` is T_m, the loop's default period (200 Hz; ``LabCore`` accepts 50-1000
Hz) and the one period the planned manoeuvres are made for (the revolve's shipped plans,
the throw's planning on the web side: see :func:`server.control.manoeuvres.rate_refusal`).
``CAMERA_PERIOD`` is T_c, the default camera's frame period; what the controllers use is
the period the camera actually delivers (``Estimate.frame_period``, measured by the
supervisor).
"""

from __future__ import annotations

LOOP_PERIOD = 0.005
CAMERA_PERIOD = 0.030
