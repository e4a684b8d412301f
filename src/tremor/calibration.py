"""Stereo calibration of the microscope from checkerboard image pairs."""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from tremor import io


@dataclass
class StereoRig:
    """A calibrated stereo pair: ``x_right = R @ x_left + T`` (mm).

    Attributes
    ----------
    K_left, K_right : (3, 3) ndarray
        Camera matrices, px.
    dist_left, dist_right : (k,) ndarray
        OpenCV distortion coefficients.
    R : (3, 3) ndarray
        Rotation of the right camera relative to the left.
    T : (3,) ndarray
        Translation of the right camera relative to the left, mm.
    image_size : tuple of int
        (width, height), px.
    """

    K_left: np.ndarray
    dist_left: np.ndarray
    K_right: np.ndarray
    dist_right: np.ndarray
    R: np.ndarray
    T: np.ndarray
    image_size: tuple[int, int]

    @property
    def P_left(self) -> np.ndarray:
        """(3, 4) projection matrix of the left camera for undistorted pixels."""
        return self.K_left @ np.hstack([np.eye(3), np.zeros((3, 1))])

    @property
    def P_right(self) -> np.ndarray:
        """(3, 4) projection matrix of the right camera for undistorted pixels."""
        return self.K_right @ np.hstack([self.R, self.T.reshape(3, 1)])

    def camera(self, side: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(K, dist, rvec, tvec) of one camera, ``side`` 'left' or 'right'."""
        if side == "left":
            return self.K_left, self.dist_left, np.zeros(3), np.zeros(3)
        if side == "right":
            return self.K_right, self.dist_right, cv2.Rodrigues(self.R)[0].ravel(), self.T.astype(float)
        raise ValueError(f"side must be 'left' or 'right', not {side!r}")

    def project(self, points: np.ndarray, side: str) -> np.ndarray:
        """Project (n, 3) left-camera points (mm) to (n, 2) distorted pixels of one camera."""
        points = np.asarray(points, dtype=float).reshape(-1, 3)
        if len(points) == 0:
            return np.zeros((0, 2))
        K, dist, rvec, tvec = self.camera(side)
        pixels, _ = cv2.projectPoints(points, rvec, tvec, K, dist)
        return pixels.reshape(-1, 2)

    def undistort(self, pixels: np.ndarray, side: str) -> np.ndarray:
        """Map (n, 2) distorted pixels of one camera to undistorted pixels (same K)."""
        pixels = np.asarray(pixels, dtype=float).reshape(-1, 1, 2)
        if len(pixels) == 0:
            return np.zeros((0, 2))
        K, dist, _, _ = self.camera(side)
        return cv2.undistortPoints(pixels, K, dist, P=K).reshape(-1, 2)

    def to_datasets(self) -> dict[str, np.ndarray]:
        """The contract's calibration.h5 datasets."""
        return {
            "K_left": self.K_left, "K_right": self.K_right,
            "dist_left": self.dist_left, "dist_right": self.dist_right,
            "R": self.R, "T": self.T,
            "P_left": self.P_left, "P_right": self.P_right,
        }

    @classmethod
    def from_h5(cls, path: str | os.PathLike) -> "StereoRig":
        """Load a calibration.h5 (or a simulator truth file, which has the same keys)."""
        data, attrs = io.read_h5(path)
        missing = [key for key in ("K_left", "K_right", "dist_left", "dist_right", "R", "T") if key not in data]
        if missing or "image_size" not in attrs:
            raise io.InputError(f"{path}: not a calibration file (missing {', '.join(missing) or 'attr image_size'})")
        width, height = (int(v) for v in attrs["image_size"])
        return cls(
            data["K_left"], np.ravel(data["dist_left"]), data["K_right"], np.ravel(data["dist_right"]),
            data["R"], np.ravel(data["T"]), (width, height),
        )
