"""Physics of the Flying Ball and Beam: parameters, hybrid dynamics, linearization.

No web, no hardware: a notebook can ``import sim`` alone.
"""

from sim import batch
from sim.linearize import linearize
from sim.params import Params
from sim.plant import Plant
from sim.simulate import Trajectory, simulate
from sim.state import CONTACTS, Event, State

__all__ = [
    "CONTACTS",
    "Event",
    "Params",
    "Plant",
    "State",
    "Trajectory",
    "batch",
    "linearize",
    "simulate",
]
