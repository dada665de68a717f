"""The lab's routes, one :class:`fastapi.APIRouter` per concern; :mod:`server.api.app`
includes them, and each gets the lab and the caller's role from :mod:`server.api.deps`."""
