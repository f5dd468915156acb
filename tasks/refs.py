"""What tasks pass each other: a reference to a cache entry, never arrays."""

from pydantic import BaseModel

__all__ = ["StageRef", "STAGE_VERSIONS"]

#: Bump a stage's version when its code changes the meaning of its output: keys change, so old
#: entries are no longer used (and ``anthrotap cache gc`` removes them).
STAGE_VERSIONS = {"decode": 1, "mesh_recovery": 1, "projection": 1, "visibility": 2, "flow": 2, "filtering": 2,
                  "metrics": 1, "export": 1}


class StageRef(BaseModel):
    """A committed stage result."""

    stage: str
    key: str
    hit: bool  #: True if it came from the cache
    seconds: float  #: time spent (reading the cache on a hit)
