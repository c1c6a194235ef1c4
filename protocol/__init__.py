"""lmid's shared vocabulary: plant models, errors, and (later) keys and message schemas.

Every other package speaks through this one. A plant model is a deterministic finite-state
automaton (DFSA) G = (Q, Σ, δ, q₀) with a characteristic value χ per state, a controllable
flag per event and a termination probability θ per state, as in §2 of Wang, Ray & Khatkhate
(2005). `load_plant("pioneer-2at")` gives the paper's reference robot.
"""

from protocol.errors import LmidError, PlantError, PlantWarning
from protocol.plant import Event, Plant, State
from protocol.plant_io import load_plant, plant_from_mapping, plant_to_mapping, shipped_plants

__all__ = [
    "Event",
    "LmidError",
    "Plant",
    "PlantError",
    "PlantWarning",
    "State",
    "load_plant",
    "plant_from_mapping",
    "plant_to_mapping",
    "shipped_plants",
]
