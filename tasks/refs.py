"""What tasks pass each other: a reference to a cache entry, never arrays."""

from pydantic import BaseModel

__all__ = ["StageRef"]


class StageRef(BaseModel):
    """A committed stage result."""

    stage: str
    key: str
    hit: bool  #: True if it came from the cache
    seconds: float  #: time spent (reading the cache on a hit)
