"""Figures, one function per figure, written as PNG with matplotlib's Agg backend."""
from __future__ import annotations

from pathlib import Path
from typing import Mapping

import matplotlib

matplotlib.use("Agg")
import cv2  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from tremor.colour import ColourModel, probability_image  # noqa: E402
from tremor.detection import detect_blobs  # noqa: E402

KIND_COLOURS = {"background": "tab:blue", "tool": "tab:green"}


def colour_model_figure(
    path: str | Path,
    image: np.ndarray,
    models: Mapping[str, ColourModel],
    *,
    masks: Mapping[str, np.ndarray] | None = None,
    title: str = "",
    **detect_params,
) -> Path:
    """An annotated frame, each kind's probability image, the detections and each model's decision.

    Parameters
    ----------
    path : path-like
        The PNG to write.
    image : (h, w, 3) uint8
        A BGR frame (e.g. an annotated colour-marker image).
    models : mapping
        Marker kind to ColourModel.
    masks : mapping, optional
        Marker kind to (h, w) bool annotation, outlined on the frame.
    title : str
        Figure title (e.g. the session id).
    detect_params
        Passed to :func:`detection.detect_blobs`.

    Returns
    -------
    Path
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    kinds = list(models)
    rgb = image[..., ::-1]
    fig, axes = plt.subplots(2, 1 + len(kinds), figsize=(5 * (1 + len(kinds)), 8), squeeze=False)
    ax = axes[0, 0]
    ax.imshow(rgb)
    for kind, mask in (masks or {}).items():
        ax.contour(mask.astype(float), levels=[0.5], colors=KIND_COLOURS.get(kind, "red"), linewidths=0.8)
    ax.set_title("annotated frame" if masks else "frame")
    ax = axes[1, 0]
    ax.imshow(rgb)
    for kind in kinds:
        blobs = detect_blobs(models[kind], image, **detect_params)
        ax.scatter(blobs["x"], blobs["y"], s=60, facecolors="none", edgecolors="red" if kind == "tool" else "yellow",
                   linewidths=1.2, label=f"{kind}: {len(blobs['x'])} blobs")
    ax.legend(loc="lower right", fontsize=8)
    ax.set_title("detections")
    for column, kind in enumerate(kinds, start=1):
        model = models[kind]
        shown = axes[0, column].imshow(probability_image(model, image), vmin=0, vmax=1, cmap="gray")
        axes[0, column].set_title(f"P({kind} marker)")
        fig.colorbar(shown, ax=axes[0, column], fraction=0.035)
        ax = axes[1, column]
        ax.imshow(np.log1p(model.histogram).T, origin="lower", aspect="auto", cmap="magma", extent=(0, 180, 0, 256))
        ax.contour(np.arange(180) + 0.5, np.arange(256) + 0.5, model.lut.T, levels=[0.5], colors="cyan", linewidths=1)
        choice = (f"{model.n_components} components by BIC over {int(model.bic_components.min())}.."
                  f"{int(model.bic_components.max())}" if len(model.bic) else f"{model.n_components} components (forced)")
        ax.set_title(f"{kind}: marker hue-saturation histogram\n{choice}; cyan: posterior 0.5", fontsize=9)
        ax.set_xlabel("hue (OpenCV, 0..179)")
        ax.set_ylabel("saturation")
        ax.text(2, 5, f"value >= {model.value_min:.0f}, area {model.area_min:.0f}..{model.area_max:.0f} px",
                color="white", fontsize=8)
    for ax in axes[:, 0].tolist() + axes[0, 1:].tolist():
        ax.set_xticks([])
        ax.set_yticks([])
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path
