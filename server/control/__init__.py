"""Control building blocks (pure numpy/scipy): PID, cascade, thesis blocks, Kalman, LQR.

No web, no hardware: a notebook can ``import server.control`` beside ``sim``.
"""
