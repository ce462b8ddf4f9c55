"""``nvsm serve``: a local web page to try a run on photos, and its JSON endpoint (Flask).

Flask is an optional dependency (``pip install 'nvsm[app]'``); this package imports it only when
an app is made (:func:`~nvsm.app.server.require_flask` says how to install it when it is missing).
"""

from nvsm.app.server import ServeConfig, UploadError, create_app, decode_upload, predict_upload, require_flask, serve

__all__ = ["ServeConfig", "UploadError", "create_app", "decode_upload", "predict_upload", "require_flask", "serve"]
