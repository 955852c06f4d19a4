"""Publishers: where estimates go (CAN, zenoh). The service loop calls them; they never block it."""

from service.publish.base import Publisher, StatusSnapshot

__all__ = ["Publisher", "StatusSnapshot"]
