"""Policy server for robots: WebSocket + msgpack, one streaming Agent per connection.

The wire format and image codec live in the torch-free client package `adageovln_client`
(packages/adageovln-client), which robots install alone; the server imports the same modules.
"""

try:
    import adageovln_client  # noqa: F401
    import msgpack  # noqa: F401
    import websockets  # noqa: F401
except ImportError as exc:  # pragma: no cover - depends on the installation
    raise ImportError(
        f"adageovln.serving needs {exc.name}: pip install 'adageovln[serve]' (and packages/adageovln-client)"
    ) from exc

from adageovln.serving.config import ServerConfig, is_loopback
from adageovln.serving.scheduler import FairScheduler, JobResult
from adageovln.serving.server import PolicyServer, ServerThread
from adageovln.serving.session import Session

__all__ = ["FairScheduler", "JobResult", "PolicyServer", "ServerConfig", "ServerThread", "Session", "is_loopback"]
