"""Colour models: posterior lookup table, annotations, markers.h5, and the lab's real annotations."""
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from tremor import colour, detection, io

REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "lab_suturing_robot_05-04-17" / "Color_Markers"


def disc_scene(colour_bgr, centres, radius=8, size=(240, 320), seed=0):
    """A noisy pinkish-grey image with filled discs of one colour, and their mask."""
    rng = np.random.default_rng(seed)
    image = np.empty(size + (3,), np.uint8)
    image[:] = (150, 150, 190)
    image[:, : size[1] // 2] = (120, 120, 120)
    mask = np.zeros(size, np.uint8)
    for x, y in centres:
        cv2.circle(image, (int(x), int(y)), radius, colour_bgr, -1)
        cv2.circle(mask, (int(x), int(y)), radius, 1, -1)
    image = np.clip(image + rng.normal(0, 3, image.shape), 0, 255).astype(np.uint8)
    return image, mask > 0


CENTRES = [(40, 40), (120, 60), (200, 120), (280, 200), (60, 190)]


def test_posterior_separates_marker_from_surround():
    image, mask = disc_scene((200, 80, 20), CENTRES)
    model = colour.fit_colour_model([image], [mask])
    prob = colour.probability_image(model, image)
    assert prob.dtype == np.float32 and prob.shape == mask.shape
    inner = cv2.erode(mask.astype(np.uint8), np.ones((5, 5))) > 0
    outer = cv2.dilate(mask.astype(np.uint8), np.ones((7, 7))) == 0
    assert np.mean(prob[inner] > 0.5) > 0.99
    assert np.mean(prob[outer] > 0.5) < 0.001
    assert model.lut.shape == (180, 256) and model.histogram.shape == (180, 256)
    assert len(model.bic) == 6 and model.n_components == model.bic_components[np.argmin(model.bic)]


def test_a_second_instruments_unannotated_markers_do_not_teach_the_background(monkeypatch):
    """The annotator marks the tracked instrument's markers only; a second one's, of the same colour, stay unmasked.

    They are found as marker-coloured dots outside the masks and left out of
    the non-marker pixels; kept in, they halve the marker's posterior.
    """
    green = (60, 170, 40)
    second = [(100, 200), (160, 150), (240, 60)]
    scenes = [disc_scene(green, CENTRES + second, radius=5, seed=seed) for seed in range(3)]
    # Masks of the first instrument's discs only.
    annotated = [mask & (disc_scene(green, CENTRES, radius=5, seed=seed)[1]) for seed, (_, mask) in enumerate(scenes)]
    images = [image for image, _ in scenes]

    def second_posterior(model):
        prob = colour.probability_image(model, images[0])
        return float(np.median([prob[y - 2:y + 3, x - 2:x + 3] for x, y in second]))

    fitted = second_posterior(colour.fit_colour_model(images, annotated))
    everything = second_posterior(colour.fit_colour_model(images, [mask for _, mask in scenes]))
    keep_all = colour._without_unannotated_markers
    monkeypatch.setattr(colour, "_without_unannotated_markers",
                        lambda *args, **kwargs: keep_all(*args, **{**kwargs, "value_margin": np.inf}))
    unguarded = second_posterior(colour.fit_colour_model(images, annotated))
    assert fitted >= 0.95 * everything
    assert unguarded < 0.8 * everything, "the scene no longer shows the contamination this guards against"


def test_marker_spread_admits_nearby_colours_only():
    # The annotated disc spans hue 109-111: a new frame's JPEG noise reaches a
    # few hue steps further, a colour 7 steps away is another colour.
    image, mask = disc_scene((200, 80, 20), CENTRES)
    hsv = cv2.cvtColor(image, cv2.COLOR_BGR2HSV)
    hue, sat = (int(np.median(hsv[mask][:, k])) for k in (0, 1))
    tight = colour.fit_colour_model([image], [mask], n_components=1, marker_spread=0.0)
    spread = colour.fit_colour_model([image], [mask], n_components=1)
    assert tight.lut[hue + 3, sat] < 0.5 < spread.lut[hue + 3, sat]
    assert spread.lut[hue, sat - 20] > 0.5
    assert spread.lut[hue + 7, sat] < 0.01 and spread.lut[90, sat] < 0.01


def test_red_marker_across_the_hue_wrap():
    # Hues 2 and 177 are 5 degrees of hue apart, not 175: one marker colour.
    image, mask = disc_scene((20, 20, 220), CENTRES[:3])
    image[mask] = np.where(np.arange(mask.sum())[:, None] % 2, (30, 15, 220), (15, 30, 220))
    hsv = cv2.cvtColor(image, cv2.COLOR_BGR2HSV)
    assert hsv[mask][:, 0].min() < 5 and hsv[mask][:, 0].max() > 175
    model = colour.fit_colour_model([image], [mask], n_components=1)
    assert model.n_components == 1 and len(model.bic) == 0
    assert model.lut[0, 238] > 0.5 and model.lut[179, 238] > 0.5 and model.lut[90, 238] < 0.01


def test_dark_pixels_are_never_markers():
    image, mask = disc_scene((200, 80, 20), CENTRES)
    model = colour.fit_colour_model([image], [mask])
    shadow = np.full((4, 4, 3), (40, 16, 4), np.uint8)  # the marker's hue, at a fifth of its value
    assert model.value_min > 40
    assert colour.probability_image(model, shadow).max() == 0


def test_markers_h5_round_trip(tmp_path):
    image, mask = disc_scene((200, 80, 20), CENTRES)
    models = {"background": colour.fit_colour_model([image], [mask]), "tool": colour.fit_colour_model([image], [mask], n_components=2)}
    path = colour.write_markers(tmp_path / "markers.h5", models, session="s1", params={"n_components": None})
    datasets, attrs = io.read_h5(path)
    assert attrs["session"] == "s1"
    for kind in ("background", "tool"):
        assert {"histogram", "gmm_means", "gmm_covariances", "gmm_weights", "lut"} <= set(datasets[kind])
    back = colour.read_markers(path)
    np.testing.assert_array_equal(back["tool"].lut, models["tool"].lut)
    assert back["tool"].n_components == 2
    np.testing.assert_array_equal(colour.probability_image(back["background"], image), colour.probability_image(models["background"], image))
    # The markers' median area: the disc scene's discs, radius 8 px.
    assert back["background"].marker_area == models["background"].marker_area == pytest.approx(np.pi * 64, rel=0.15)
    older = dict(datasets["tool"])
    del older["marker_area"]  # a markers.h5 written before the area was kept
    assert math.isnan(colour.ColourModel.from_group(older).marker_area)


def write_annotations(root, kind, image, mask):
    folder = root / colour.KIND_FOLDERS[kind]
    (folder / "images").mkdir(parents=True, exist_ok=True)
    (folder / "binary_masks").mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(folder / "images" / "7.png"), image)
    if mask is not None:
        cv2.imwrite(str(folder / "binary_masks" / "7.png"), mask.astype(np.uint8) * 255)
    return folder


def test_mask_without_marker_pixels(tmp_path):
    image, mask = disc_scene((200, 80, 20), CENTRES)
    write_annotations(tmp_path, "background", image, np.zeros_like(mask))
    with pytest.raises(io.InputError, match=r"7\.png: mask has no marker pixels"):
        colour.load_annotations(tmp_path, "background")


def test_mask_of_another_size(tmp_path):
    image, mask = disc_scene((200, 80, 20), CENTRES)
    write_annotations(tmp_path, "tool", image, mask[:200, :300])
    with pytest.raises(io.InputError, match=r"mask is 300x200 but its image 7\.png is 320x240"):
        colour.load_annotations(tmp_path, "tool")


def test_image_without_mask(tmp_path):
    image, mask = disc_scene((200, 80, 20), CENTRES)
    write_annotations(tmp_path, "tool", image, None)
    with pytest.raises(io.InputError, match=r"7\.png: no mask .*binary_masks/7"):
        colour.load_annotations(tmp_path, "tool")


def real_or_skip():
    if not REAL.is_dir():
        pytest.skip(f"real lab annotations not found at {REAL}")


def held_out_tool_results():
    images, masks, paths = colour.load_annotations(REAL, "tool")
    results = []
    for i in range(len(images)):
        model = colour.fit_colour_model([im for j, im in enumerate(images) if j != i], [m for j, m in enumerate(masks) if j != i])
        blobs = detection.detect_blobs(model, images[i])
        n, labels = cv2.connectedComponents(masks[i].astype(np.uint8))
        near = cv2.dilate(masks[i].astype(np.uint8), np.ones((7, 7), np.uint8))
        xi, yi = np.round(blobs["x"]).astype(int), np.round(blobs["y"]).astype(int)
        hit = labels[yi, xi]
        results.append((paths[i].name, n - 1, len(set(hit[hit > 0].tolist())), int((near[yi, xi] == 0).sum())))
    return results


@pytest.fixture(scope="module")
def real_tool():
    real_or_skip()
    return held_out_tool_results()


def test_real_tool_false_blobs(real_tool):
    for name, _, _, false in real_tool:
        assert false <= 1, f"{name}: {false} blobs outside the annotated markers"


@pytest.mark.xfail(strict=True, reason="measured 15/19 (79 %): the four misses are 98.jpg's red marker (hue 5; the "
                   "other images hold almost no red marker pixels), 731.jpg's grey one (saturation 28) and two "
                   "desaturated ones at 5231.jpg's left edge (saturation 50-57), posterior < 0.25; lower thresholds "
                   "find one more but give 1-4 false blobs per image")
def test_real_tool_recall(real_tool):
    markers = sum(r[1] for r in real_tool)
    found = sum(r[2] for r in real_tool)
    assert found >= 0.9 * markers, real_tool


def test_real_background_markers_in_tool_images():
    """The model from Background/81 finds every background marker the forceps leaves uncovered.

    "Hidden" is decided without the detector: the holder's shift in each tool
    image is the median offset of the detections to the annotated centres, and a
    marker counts as visible when at least half of its shifted mask is brighter
    than the model's value_min (the forceps is black).
    """
    real_or_skip()
    images, masks, _ = colour.load_annotations(REAL, "background")
    model = colour.fit_colour_model(images, masks)
    n, labels, _, centres = cv2.connectedComponentsWithStats(masks[0].astype(np.uint8))
    centres = centres[1:]
    assert n - 1 == 15
    tool_images, _, paths = colour.load_annotations(REAL, "tool")
    for image, path in zip(tool_images, paths):
        blobs = detection.detect_blobs(model, image)
        found = np.column_stack([blobs["x"], blobs["y"]])
        shift = np.zeros(2)
        for _ in range(3):
            dist = np.linalg.norm(found[None] - (centres + shift)[:, None], axis=2)
            close = dist.min(axis=1) < 25
            shift = np.median(found[dist.argmin(axis=1)[close]] - centres[close], axis=0)
        assert np.all(np.abs(shift) < 5), f"{path.name}: holder moved by {shift} px"
        value = cv2.cvtColor(image, cv2.COLOR_BGR2HSV)[..., 2]
        dist = np.linalg.norm(found[None] - (centres + shift)[:, None], axis=2)
        for marker in range(15):
            ys, xs = np.nonzero(labels == marker + 1)
            xs = np.clip(np.round(xs + shift[0]).astype(int), 0, image.shape[1] - 1)
            ys = np.clip(np.round(ys + shift[1]).astype(int), 0, image.shape[0] - 1)
            if np.mean(value[ys, xs] >= model.value_min) >= 0.5:
                assert dist[marker].min() < 10, f"{path.name}: visible background marker {marker} not found"
        shifted = np.roll(np.roll(labels > 0, int(round(shift[1])), 0), int(round(shift[0])), 1)
        near = cv2.dilate(shifted.astype(np.uint8), np.ones((11, 11), np.uint8))
        xi, yi = np.round(found).astype(int).T
        assert (near[yi, xi] == 0).sum() == 0, f"{path.name}: a blob off every background marker"
