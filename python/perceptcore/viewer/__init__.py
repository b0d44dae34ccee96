"""``perceptcore view``: a forward model or a tracking run, live in the browser.

:func:`open_target` reads what to show (a model file, a forward-model run folder, a ``track``
output folder, or a model file tracked through footage); :func:`view` serves it on a local
port with the pages and assets shipped in ``static/`` (no internet access needed).
"""

from .server import ViewerServer, ViewSettings, view
from .targets import ModelTarget, TrackTarget, open_target

__all__ = ["ModelTarget", "TrackTarget", "ViewSettings", "ViewerServer", "open_target", "view"]
