"""The bottom layer, shared by the DEM and the air model: dataclass pytrees
(``pytree``) and segment geometry (``geometry``: the closest point of a wall, distances
from walls, a point-in-polygon test). It imports nothing else of silojax."""
