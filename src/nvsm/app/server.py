"""The Flask app of ``nvsm serve``: one page (``GET /``) and its JSON endpoints.

``POST /predict`` takes a ``multipart/form-data`` upload: ``image`` (the photo file), optional
``box`` (``x0,y0,x1,y1`` photo pixels, or a JSON list), optional ``focal`` (pixels) and ``overlay``
(``0``: no overlay picture). Without a box, the detector finds the objects (:mod:`nvsm.detect`);
with one, that box is the object. The answer is :func:`predict_upload`'s JSON. Bad uploads get a
4xx JSON ``{"error": ...}`` answer and the server goes on: 400 (no ``image`` field, not an image, a
truncated file, a bad box or focal), 413 (a body over ``max_upload_mb``, or a photo of more than
``max_pixels`` pixels: a decompression bomb is refused from its header, before it is decoded), 422
(no box and no detector). Predictions run one at a time (a lock): the model is not shared between
threads.
"""

from __future__ import annotations

import base64
import io
import json
import logging
import math
import threading
from importlib import resources
from typing import Any

from nvsm.api import LoadedRun
from nvsm.configs.serve import ServeConfig
from nvsm.io import json_text
from nvsm.viz import draw_cuboid_in_camera

log = logging.getLogger(__name__)

LOCAL_HOSTS = ("127.0.0.1", "localhost", "::1")
"""Hosts only this machine reaches."""


class UploadError(ValueError):
    """A bad upload: ``status`` is the HTTP status of the answer (400, 413, 422)."""

    def __init__(self, message: str, status: int = 400):
        super().__init__(message)
        self.status = status


def require_flask() -> Any:
    """The ``flask`` module.

    Raises:
        ImportError: Flask is not installed (the message says how to install it).
    """
    try:
        import flask
    except ImportError:
        raise ImportError("nvsm serve needs Flask: pip install 'nvsm[app]' (or pip install flask)") from None
    return flask


def decode_upload(data: bytes, max_pixels: int) -> Any:
    """The upright RGB ``PIL.Image`` of an uploaded file (EXIF orientation applied, as
    :func:`nvsm.data.format.open_photo` does for files).

    Raises:
        UploadError: empty or not an image (400), more than ``max_pixels`` pixels (413, read from
            the header before decoding), truncated or undecodable (400).
    """
    from PIL import Image, ImageOps, UnidentifiedImageError

    if not data:
        raise UploadError("image: the upload is empty")
    try:
        im = Image.open(io.BytesIO(data))
    except Image.DecompressionBombError as exc:
        raise UploadError(f"image: refused, a decompression bomb ({exc})", 413) from None
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError):
        raise UploadError("image: not an image file (PNG, JPEG, WebP, ... expected)") from None
    w, h = im.size
    if w * h > max_pixels:
        raise UploadError(f"image: {w}x{h} is {w * h} pixels, over the {max_pixels} accepted", 413)
    try:
        im.load()
        return ImageOps.exif_transpose(im).convert("RGB")
    except (OSError, SyntaxError, ValueError) as exc:
        raise UploadError(f"image: cannot decode it ({' '.join(str(exc).split())[:160]})") from None


def parse_box(text: str | None) -> tuple[float, float, float, float] | None:
    """A form's ``box`` field: ``x0,y0,x1,y1`` or a JSON list of 4 numbers (``None``/empty: no box).

    Raises:
        UploadError: anything else (400).
    """
    if text is None or not text.strip():
        return None
    try:
        vals = json.loads(text) if text.strip().startswith("[") else [float(v) for v in text.split(",")]
        box = tuple(float(v) for v in vals)
    except (ValueError, TypeError):
        box = ()
    if len(box) != 4 or not all(math.isfinite(v) for v in box):
        raise UploadError(f"box: expected x0,y0,x1,y1 (4 numbers), got {text[:80]!r}")
    return box  # type: ignore[return-value]


def detector_name(detector: Any) -> str | None:
    """The registry name of a :class:`nvsm.detect.Detector` (``"custom"`` for another callable, ``None``: none)."""
    if detector is None:
        return None
    return getattr(getattr(detector, "config", None), "detector", "custom")


def overlay_data_url(image: Any, ranges: Any, predictions: list) -> str:
    """The photo with every prediction's cuboid (front face green) and box (yellow) drawn on it, as
    a ``data:image/jpeg;base64`` URL."""
    width = max(3, round(max(image.size) / 400))
    img = image
    for p in predictions:
        img = draw_cuboid_in_camera(img, ranges, p.rotation, p.translation, p.camera, p.box, width=width)
    buf = io.BytesIO()
    img.save(buf, "JPEG", quality=90, subsampling=0)  # full-resolution colour: thin lines stay yellow
    return "data:image/jpeg;base64," + base64.b64encode(buf.getvalue()).decode("ascii")


def predict_upload(
    run: LoadedRun,
    detector: Any,
    data: bytes,
    box: str | None = None,
    focal: str | None = None,
    overlay: bool = True,
    max_pixels: int = 50_000_000,
    detector_error: str | None = None,
) -> dict[str, Any]:
    """What ``POST /predict`` answers for an uploaded photo.

    Returns:
        ``{"image_size": [H, W], "source": "box" | "detector", "detector": NAME | None,
        "objects": [record, ...], "overlay": DATA_URL}``: one record per object
        (:meth:`nvsm.api.PosePrediction.to_dict`: degrees, distance, confidence, box, rotation, and
        ``detector_score``/``detector_label`` for detected objects); ``objects`` is empty when the
        detector found nothing; no ``overlay`` when ``overlay`` is false.

    Raises:
        UploadError: a bad upload, box or focal (400), too many pixels (413), no box without a
            detector (422, with ``detector_error``).
    """
    img = decode_upload(data, max_pixels)
    b = parse_box(box)
    f = None
    if focal is not None and focal.strip():
        try:
            f = float(focal)
        except ValueError:
            f = -1.0
        if not (math.isfinite(f) and f > 0):
            raise UploadError(f"focal: a positive number of pixels, got {focal[:40]!r}")
    if b is None and detector is None:
        raise UploadError(f"no box given and no detector ({detector_error or 'none configured'}): draw a box", 422)
    try:
        if b is None:
            run.detector = detector
            preds = run.predict(img, box="detect", focal=f)
        else:
            preds = [run.predict(img, box=b, focal=f)]
    except (ValueError, TypeError) as exc:
        raise UploadError(str(exc)) from None
    out: dict[str, Any] = {
        "image_size": [img.height, img.width],
        "source": "box" if b is not None else "detector",
        "detector": detector_name(detector) if b is None else None,
        "objects": [p.to_dict() for p in preds],
    }
    if overlay:
        out["overlay"] = overlay_data_url(img, run.model.mesh.ranges, preds)
    return out


def _about(
    run: LoadedRun, detector: Any, cfg: ServeConfig, detector_error: str | None, name: str | None
) -> dict[str, Any]:
    """What ``GET /info`` answers: the run, its method and category, the detector and the upload limits."""
    return {
        "run": name or str(run.path.parent if run.path.name == "model.pt" else run.path),
        "method": run.method,
        "category": run.category,
        "detector": detector_name(detector),
        "detector_error": detector_error,
        "max_upload_mb": cfg.max_upload_mb,
        "max_pixels": cfg.max_pixels,
    }


def create_app(
    run: LoadedRun,
    detector: Any = None,
    config: ServeConfig | None = None,
    detector_error: str | None = None,
    name: str | None = None,
) -> Any:
    """The Flask app serving ``run``.

    Args:
        run: the loaded run.
        detector: what finds the objects when no box is given (a :class:`nvsm.detect.Detector` or
            any callable of the same kind); ``None``: the page asks for a box.
        config: upload limits (:class:`ServeConfig`).
        detector_error: why there is no detector (shown on the page).
        name: the run's name on the page (default: its folder).

    Raises:
        ImportError: Flask is not installed (:func:`require_flask`).
    """
    flask = require_flask()
    cfg = config or ServeConfig()
    app = flask.Flask("nvsm.app")
    app.config["MAX_CONTENT_LENGTH"] = int(cfg.max_upload_mb * 2**20)
    lock = threading.Lock()
    page = resources.files("nvsm.app").joinpath("page.html").read_text()
    about = _about(run, detector, cfg, detector_error, name)

    def fail(message: str, status: int):
        log.warning("%d: %s", status, message)
        return flask.jsonify({"error": message}), status

    @app.get("/")
    def index():
        return flask.Response(page, mimetype="text/html")

    @app.get("/info")
    def info():
        return flask.jsonify(about)

    @app.post("/predict")
    def predict():
        upload = flask.request.files.get("image")
        if upload is None:
            return fail("image: no file in the form field 'image' (multipart/form-data)", 400)
        form = flask.request.form
        try:
            with lock:
                out = predict_upload(
                    run,
                    detector,
                    upload.read(),
                    form.get("box"),
                    form.get("focal"),
                    overlay=form.get("overlay", "1") != "0",
                    max_pixels=cfg.max_pixels,
                    detector_error=detector_error,
                )
        except UploadError as exc:
            return fail(str(exc), exc.status)
        log.info("%s: %d object(s)", upload.filename or "upload", len(out["objects"]))
        return flask.Response(json_text(out), mimetype="application/json")  # strict JSON: NaN as null

    @app.errorhandler(413)
    def too_large(_exc):
        return fail(f"image: the upload is over {cfg.max_upload_mb:g} MB", 413)

    @app.errorhandler(500)
    def crashed(exc):
        log.error("internal error: %s", exc)
        return fail(f"internal error ({type(exc).__name__}); the server goes on", 500)

    return app


def serve(run: LoadedRun, config: ServeConfig | None = None, detect: Any = None, strict: bool = False) -> None:
    """Serve ``run``'s page until interrupted (``nvsm serve``), with the werkzeug server Flask uses.

    Args:
        run: the loaded run.
        config: where to listen (:class:`ServeConfig`; default ``127.0.0.1:8000``, this machine only).
        detect: the detector's :class:`nvsm.detect.DetectConfig` (default: its defaults).
        strict: a detector that cannot be loaded is an error (else a warning, and the page asks for a box).

    Raises:
        ImportError: no Flask.
        ValueError: with ``strict``, a detector that cannot be loaded (e.g. no weights).
        OSError: the address cannot be bound (in use, not this machine's).
    """
    from werkzeug.serving import make_server

    from nvsm.detect import DetectConfig, Detector

    require_flask()
    cfg = config or ServeConfig()
    detector, why = None, None
    try:
        detector = Detector(detect or DetectConfig(), run.category).load()
    except ValueError as exc:  # no weights (DetectorWeightsError), a category COCO lacks
        if strict:
            raise
        why = " ".join(str(exc).split())
        log.warning("no detector, the page asks for a box: %s", why)
    server = make_server(cfg.host, cfg.port, create_app(run, detector, cfg, why), threaded=True)
    if cfg.host in LOCAL_HOSTS:
        reach = "localhost only: other machines cannot reach it (--host 0.0.0.0 opens it to the network)"
    else:
        reach = f"bound to {cfg.host}: other machines on that network can reach it and use the model"
    log.info("serving %s at http://%s:%d/ (%s); Ctrl-C stops", run.path, cfg.host, server.server_port, reach)
    try:
        server.serve_forever()
    finally:
        server.server_close()
