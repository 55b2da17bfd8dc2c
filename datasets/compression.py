"""Lossy coding of an 8-bit grey image as a camera's stream would: JPEG or one MPEG-4 frame.

- JPEG at a quality through ``cv2.imencode`` / ``cv2.imdecode``;
- MPEG-4 Part 2 through OpenCV's FFmpeg writer (fourcc 'mp4v') into a temporary
  file and read back: a lone frame is an intra frame at FFmpeg's default quantiser
  (about 9 kB for 640x480, the size of a 3.5 Mbit/s stream at 50 fps; no inter-frame
  artefacts). OpenCV's writer and reader pair darkens by 2-5 DN (its colour
  conversions, clipped at 0): kept, as a reader of such a video sees it.
- ``chroma=True`` codes a colour image (the blue channel's infrared response
  :data:`CHROMA_GAINS_BGR`) with 4:2:0 chroma subsampling and reads it back as the
  mean of its channels, as readers that average the channels do, so the
  subsampling shows in the grey image (through a luma reader it would not).
"""

from __future__ import annotations

import os
import tempfile

import cv2
import numpy as np

from datasets.errors import SceneError

__all__ = ["CHROMA_GAINS_BGR", "CODECS", "mpeg4_frame", "round_trip"]

CODECS = ("jpeg", "mpeg4")
CHROMA_GAINS_BGR = (0.8, 1.0, 1.0)
"""Infrared response of the blue, green and red channels of a colour sensor (``chroma=True``)."""


def round_trip(img8: np.ndarray, codec: str, quality: int = 75, chroma: bool = False) -> np.ndarray:
    """Code and decode an 8-bit grey image.

    Parameters
    ----------
    img8 : (height, width) uint8, DN
    codec : {"jpeg", "mpeg4"}
    quality : int
        JPEG quality, 1-100 (MPEG-4: FFmpeg's default quantiser).
    chroma : bool
        Code as colour, 4:2:0, and read back as the mean of the channels.

    Returns
    -------
    (height, width) uint8, DN

    Raises
    ------
    SceneError
        For an unknown codec, or when OpenCV cannot write or read the MPEG-4 frame.
    """
    if codec not in CODECS:
        raise SceneError(f"compression codec must be one of {CODECS}, got {codec!r}")
    if chroma:
        src = np.clip(np.rint(img8[..., None] * np.array(CHROMA_GAINS_BGR)), 0, 255).astype(np.uint8)
    else:
        src = img8
    if codec == "jpeg":
        params = [cv2.IMWRITE_JPEG_QUALITY, int(quality)]
        if chroma:
            params += [cv2.IMWRITE_JPEG_SAMPLING_FACTOR, cv2.IMWRITE_JPEG_SAMPLING_FACTOR_420]
        ok, buf = cv2.imencode(".jpg", src, params)
        out = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED if not chroma else cv2.IMREAD_COLOR)
    else:
        out = mpeg4_frame(src if src.ndim == 3 else cv2.cvtColor(src, cv2.COLOR_GRAY2BGR))
        if not chroma:
            return cv2.cvtColor(out, cv2.COLOR_BGR2GRAY)
    if chroma:
        mean = out.astype(np.float64).mean(axis=2) / np.mean(CHROMA_GAINS_BGR)
        return np.clip(np.rint(mean), 0, 255).astype(np.uint8)
    return out


def mpeg4_frame(bgr: np.ndarray) -> np.ndarray:
    """One frame through OpenCV's 'mp4v' writer and reader (a temporary file).

    Parameters
    ----------
    bgr : (height, width, 3) uint8

    Returns
    -------
    (height, width, 3) uint8, as read back.
    """
    h, w = bgr.shape[:2]
    ph, pw = h + h % 2, w + w % 2  # the codec wants even sizes
    src = cv2.copyMakeBorder(bgr, 0, ph - h, 0, pw - w, cv2.BORDER_REPLICATE)
    fd, path = tempfile.mkstemp(suffix=".avi")
    os.close(fd)
    try:
        wr = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"mp4v"), 50.0, (pw, ph), True)
        if not wr.isOpened():
            raise SceneError("CameraEffects.compression 'mpeg4' needs OpenCV's FFmpeg writer "
                             "(fourcc 'mp4v'), which this OpenCV build does not open")
        wr.write(src)
        wr.release()
        cap = cv2.VideoCapture(path)
        ok, frame = cap.read()
        cap.release()
    finally:
        os.unlink(path)
    if not ok:
        raise SceneError("CameraEffects.compression 'mpeg4': the frame written could not be read back")
    return frame[:h, :w]
