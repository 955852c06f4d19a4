"""Publishers: where estimates go (CAN, zenoh). The service loop calls them; they never block it."""

from fluxtrack.runtime.publish.base import Publisher, StatusSnapshot

__all__ = ["Publisher", "StatusSnapshot"]
