"""The paper's two examples as ready-made :class:`~saddlepath.Game` objects (SPEC §4)."""

from .pursuit_evasion import pursuit_evasion
from .unicycle import UNICYCLE_OBSTACLES, UNICYCLE_OUTER, unicycle

EXAMPLES = {"unicycle": unicycle, "pursuit-evasion": pursuit_evasion, "pursuit_evasion": pursuit_evasion}

#: default start states of the examples
START = {"unicycle": (-0.4, -0.4, 0.0, 0.0), "pursuit-evasion": (0.3, 0.3), "pursuit_evasion": (0.3, 0.3)}

__all__ = ["unicycle", "pursuit_evasion", "EXAMPLES", "START", "UNICYCLE_OBSTACLES", "UNICYCLE_OUTER"]
