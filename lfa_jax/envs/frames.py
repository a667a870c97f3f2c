"""Frame conversions of the pixel environments: luma of an RGB frame, area resize to [S, S, C]."""

from __future__ import annotations

import cv2
import numpy as np

# The side S of every environment's [S, S, C] observations unless `image_size` says otherwise.
IMAGE_SIZE = 96


def rgb_to_gray(rgb: np.ndarray) -> np.ndarray:
  """Luma Y = 0.299 R + 0.587 G + 0.114 B, rounded.

  Args:
    rgb: [H, W, 3] uint8.
  Returns:
    [H, W] uint8, within 0.51 of the exact Y (OpenCV uses 14-bit fixed point).
  """
  return cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)


def resize_frame(frame: np.ndarray, size: int) -> np.ndarray:
  """Area-resizes an image to [size, size, C].

  Args:
    frame: [H, W] or [H, W, C] uint8.
    size: output side S.
  Returns:
    a new [S, S, C] uint8 array (C = 1 for a 2-D input).
  """
  if frame.shape[:2] != (size, size):
    frame = cv2.resize(frame, (size, size), interpolation=cv2.INTER_AREA)
  else:
    frame = frame.copy()
  return frame.reshape(size, size, -1)
