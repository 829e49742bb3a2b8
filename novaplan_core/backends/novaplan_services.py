"""HTTP adapters for the public NovaPlan reference services (``/work/shared/contracts/novaplan-services.md``).

* ``NovaPlanVideoClient`` (port 7000, ``NOVAPLAN_VIDEO_SERVER_URL``): ``VideoModel``;
  Wan 2.2 full-mode jobs, videos plus their inline CoTracker3 flow overlays.
* ``NovaPlanObjectFlowClient`` (port 7001, ``NOVAPLAN_OBJECT_FLOW_SERVER_URL``): metric
  depth calibrated on a sensor prior, and TAPIP3D 3D object tracks (``FlowResult``).
* ``NovaPlanHandFlowClient`` (port 8080, ``NOVAPLAN_HAND_FLOW_SERVER_URL``): ``HandEstimator``;
  HaMeR meshes and 21 joints per detected hand.

All three raise only the typed errors of ``novaplan_core.errors`` (see ``_http``)
and bound every wait: per-request timeouts, counted retries, and a job wait budget.
"""

from novaplan_core.backends.novaplan_flow import FlowResult, NovaPlanObjectFlowClient
from novaplan_core.backends.novaplan_hand import NovaPlanHandFlowClient
from novaplan_core.backends.novaplan_video import NovaPlanVideoClient

__all__ = ["FlowResult", "NovaPlanHandFlowClient", "NovaPlanObjectFlowClient", "NovaPlanVideoClient"]
