"""Gray-code patterns and decoder: exact round trips, warped frames, robustness against the published recipe."""
import numpy as np
import pytest
from click.testing import CliRunner

from matting_render.cli import main
from matting_render.matte.baseline import decode_fixed_threshold
from matting_render.matte.decode import DecodeOptions, decode, decode_folder
from matting_render.matte.graycode import CodeSpace, frame_plan, gray_decode, gray_encode, manifest, pattern_1d


def synth_frames(cs: CodeSpace, packed: bool, flow=None, roi=None, inverse=True):
    """Frames as a camera would see them: pixel p shows the texel under q = p + flow (nearest texel)."""
    roi = roi or [0, 0, cs.width, cs.height]
    x0, y0, x1, y1 = roi
    v, u = np.mgrid[y0:y1, x0:x1].astype(np.float64)
    if flow is not None:
        u, v = u + flow[..., 0], v + flow[..., 1]
    cx = np.rint((u + cs.margin) * cs.subpixel).astype(int)
    cy = np.rint((v + cs.margin) * cs.subpixel).astype(int)
    on_screen = ((cx >= 0) & (cx < cs.cols) & (cy >= 0) & (cy < cs.rows)).astype(np.float32)[..., None]
    cx, cy = np.clip(cx, 0, cs.cols - 1), np.clip(cy, 0, cs.rows - 1)
    man = manifest(cs, packed, "exr", roi=roi, inverse=inverse)
    frames = {}
    for fr in man["frames"]:
        img = np.zeros(cx.shape + (3,), np.float32)
        for ch, pat in enumerate(fr["patterns"]):
            vals = pattern_1d(cs, tuple(pat))
            plane = vals[cx] if pat[0] == "x" else vals[cy]
            if packed:
                img[..., ch] = plane
            else:
                img[...] = plane[..., None]
        frames[fr["file"]] = img * on_screen  # rays that miss the screen see black
    frames["white.exr"] = np.ones(cx.shape + (3,), np.float32) * on_screen
    frames["black.exr"] = np.zeros(cx.shape + (3,), np.float32)
    return man, frames


def test_gray_code_properties():
    n = np.arange(1 << 14)
    g = gray_encode(n)
    assert np.array_equal(gray_decode(g), n)
    # Neighbouring codes differ in exactly one bit: a blurred edge can only confuse one bit.
    diff = g[1:] ^ g[:-1]
    assert np.all((diff & (diff - 1)) == 0)


@pytest.mark.parametrize("size", [(37, 23), (640, 480), (1280, 720)])
@pytest.mark.parametrize("packed", [False, True])
def test_encode_decode_identity(size, packed):
    W, H = size
    cs = CodeSpace(W, H)
    assert cs.bits_x == int(np.ceil(np.log2(W))) and cs.bits_y == int(np.ceil(np.log2(H)))
    man, frames = synth_frames(cs, packed)
    plan = frame_plan(cs, packed)
    assert len(plan) == (-(-2 * (cs.bits_x + cs.bits_y) // 3) if packed else 2 * (cs.bits_x + cs.bits_y))
    m = decode(man, frames)
    assert m.valid.all()
    assert np.array_equal(m.flow, np.zeros((H, W, 2), np.float32))


@pytest.mark.parametrize("packed", [False, True])
def test_subpixel_margin_code_space_round_trip(packed):
    """Every texel centre decodes to itself, including texels beyond the frame (the margin)."""
    cs = CodeSpace(40, 30, subpixel=4, margin=8)
    assert cs.cols == (40 + 16) * 4
    rng = np.random.default_rng(0)
    # Landing points on texel centres, some outside the image.
    q_u = cs.landing(rng.integers(0, cs.cols, (30, 40)))
    q_v = cs.landing(rng.integers(0, cs.rows, (30, 40)))
    v, u = np.mgrid[0:30, 0:40]
    flow = np.stack([q_u - u, q_v - v], -1)
    man, frames = synth_frames(cs, packed, flow)
    m = decode(man, frames, mask=np.ones((30, 40), bool))
    assert m.valid.all()
    np.testing.assert_allclose(m.flow, flow, atol=1e-5)


def test_warped_frames_decode_to_known_flow():
    cs = CodeSpace(64, 48, subpixel=4, margin=16)
    v, u = np.mgrid[0:48, 0:64].astype(np.float64)
    flow = np.stack([6 * np.sin(v / 9.0) + 0.1 * u - 3, -4 * np.cos(u / 7.0) + 2.5], -1)  # stays in the margin
    man, frames = synth_frames(cs, True, flow)
    m = decode(man, frames)
    moved = m.mask
    assert moved.mean() > 0.9
    assert m.valid[moved].all()
    # Nearest-texel quantisation only: at most half a texel per axis.
    assert np.abs(m.flow[moved] - flow[moved]).max() <= 0.5 / cs.subpixel + 1e-6


def degrade(frames, rng, blur_sigma=1.2, contrast=0.35, offset=0.15, noise=0.02):
    import cv2
    out = {}
    for k, img in frames.items():
        b = cv2.GaussianBlur(img, (0, 0), blur_sigma)
        out[k] = (offset + contrast * b + rng.normal(0, noise, b.shape)).astype(np.float32)
    return out


def test_uncertain_pixels_are_invalid_not_wrong_and_the_published_recipe_gets_them_wrong():
    rng = np.random.default_rng(1)
    W, H = 160, 120
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    flow = np.stack([3 * np.sin(v / 15.0) + 0.6, 2 * np.cos(u / 11.0) - 0.4], -1)
    truth_mask = np.ones((H, W), bool)

    # OpenCV's blur pads the image border, which no camera does: judge pixels 4 px or more inside it.
    inner = np.zeros((H, W), bool)
    inner[4:-4, 4:-4] = True

    cs = CodeSpace(W, H, margin=8)
    man, frames = synth_frames(cs, packed=False, flow=flow)
    m = decode(man, degrade(frames, rng), DecodeOptions(min_contrast=0.1), mask=truth_mask)
    err = np.linalg.norm(m.flow - flow, axis=-1)
    valid = m.valid & inner
    wrong = (err > 1.0) & valid   # more than the nearest-texel rounding (at most 0.71 px)
    # 0.50 measured since validity became noise-aware (0.53 before): the floor leaves room, the wrong count is the test
    assert valid.sum() > 0.4 * inner.sum(), "the decoder should still read a large part"
    assert wrong.sum() <= 0.001 * valid.sum()

    # Published recipe: plain binary, no inverses, frame / max > 190/255, on the same capture conditions.
    bcs = CodeSpace(W, H, margin=8, kind="binary")
    bman, bframes = synth_frames(bcs, packed=False, flow=flow, inverse=False)
    rng = np.random.default_rng(1)
    bm = decode_fixed_threshold(bman, degrade(bframes, rng), truth_mask)
    berr = np.linalg.norm(bm.flow - flow, axis=-1)
    assert (berr[inner] > 1.0).mean() > 0.2, "a fixed threshold misreads a large part of a low-contrast capture"
    # On the pixels our decoder marked invalid, the baseline is mostly wrong: those are truly uncertain.
    assert (berr[~m.valid & inner] > 1.0).mean() > 0.5


def test_patterns_command_writes_16bit_pngs_that_decode(tmp_path):
    import cv2
    res = CliRunner().invoke(main, ["patterns", "--width", "37", "--height", "23", "--out", str(tmp_path),
                                    "--packed"])
    assert res.exit_code == 0, res.output
    assert str(tmp_path) in res.output
    img = cv2.imread(str(tmp_path / "code_000.png"), cv2.IMREAD_UNCHANGED)
    assert img.dtype == np.uint16 and img.shape == (23, 37, 3)
    assert set(np.unique(img)) <= {0, 65535}
    # The pattern PNGs themselves, read as photos of a screen filling the view, decode to zero flow.
    m = decode_folder(tmp_path)
    assert m.valid.all() and not m.flow.any()


def test_decoder_errors_name_the_file(tmp_path):
    from matting_render.io import write_rgb_exr
    runner = CliRunner()
    res = runner.invoke(main, ["decode-graycode", str(tmp_path)])
    assert res.exit_code == 2 and "manifest.json" in res.output
    assert runner.invoke(main, ["patterns", "--width", "20", "--height", "10", "--out", str(tmp_path)]).exit_code == 0
    (tmp_path / "code_003.png").unlink()
    res = runner.invoke(main, ["decode-graycode", str(tmp_path)])
    assert res.exit_code == 2 and "code_003.png" in res.output and "not found" in res.output
    runner.invoke(main, ["patterns", "--width", "20", "--height", "10", "--out", str(tmp_path)])
    import cv2
    cv2.imwrite(str(tmp_path / "code_001.png"), np.zeros((5, 5), np.uint16))
    res = runner.invoke(main, ["decode-graycode", str(tmp_path)])
    assert res.exit_code == 2 and "code_001.png" in res.output and "5x5" in res.output
    # NaN pixels in an EXR frame.
    tmp_path = tmp_path / "exr"
    assert runner.invoke(main, ["patterns", "--width", "20", "--height", "10", "--out", str(tmp_path)]).exit_code == 0
    man = (tmp_path / "manifest.json").read_text().replace(".png", ".exr")
    (tmp_path / "manifest.json").write_text(man)
    for f in tmp_path.glob("*.png"):
        img = cv2.imread(str(f), cv2.IMREAD_UNCHANGED).astype(np.float32)[..., ::-1] / 65535
        if f.name == "code_002.png":
            img[3, 4, 1] = np.nan
        write_rgb_exr(f.with_suffix(".exr"), img)
    res = runner.invoke(main, ["decode-graycode", str(tmp_path), "--out", str(tmp_path / "dec")])
    assert res.exit_code == 2 and "code_002.exr" in res.output and "NaN" in res.output
    assert not (tmp_path / "dec").exists(), "nothing is written on bad input"


def photo_frames(cs: CodeSpace, H_true, size, shift=None, region=None, gain=1.0):
    """A camera of `size` (w, h) photographing a monitor showing the patterns: pixel p sees the texel nearest to
    H_true^-1 (p + shift) (shift only inside `region`), with transmission `gain` there. Frames by file name."""
    import cv2

    w, h = size
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    if shift is not None:
        u, v = u + shift[0] * region, v + shift[1] * region
    s = cv2.perspectiveTransform(np.stack([u, v], -1).reshape(-1, 1, 2), np.linalg.inv(H_true)).reshape(h, w, 2)
    cx, cy = np.rint(s[..., 0]).astype(int), np.rint(s[..., 1]).astype(int)
    on = (cx >= 0) & (cx < cs.cols) & (cy >= 0) & (cy < cs.rows)
    cx, cy = np.clip(cx, 0, cs.cols - 1), np.clip(cy, 0, cs.rows - 1)
    lit = on * np.where(region if region is not None else False, gain, 1.0)
    man = manifest(cs, False, "png")
    man.update(width=w, height=h, roi=[0, 0, w, h])
    frames = {man["white"]: np.repeat(lit[..., None], 3, -1).astype(np.float32),
              man["black"]: np.zeros((h, w, 3), np.float32)}
    for fr in man["frames"]:
        (pat,) = fr["patterns"]
        vals = pattern_1d(cs, tuple(pat))
        plane = (vals[cx] if pat[0] == "x" else vals[cy]) * lit
        frames[fr["file"]] = np.repeat(plane[..., None], 3, -1).astype(np.float32)
    return man, frames


def write_photo_folder(folder, man, frames):
    import json

    from matting_render.io import write_png
    folder.mkdir(parents=True)
    for name, img in frames.items():
        write_png(folder / name, np.rint(img * 65535).astype(np.uint16))
    (folder / "manifest.json").write_text(json.dumps(man))


def test_photos_with_an_object_free_reference_decode_true_flow(tmp_path):
    """A monitor seen obliquely (homography, 1.3 px per texel, not filling the view) behind a 'lens' that shifts
    the view by (4, -3) px and passes 80 % inside a disc: with --reference the flow, mask and rho come out
    right; without it, the code space is taken for image pixels and the flow is wrong."""
    import cv2
    cs = CodeSpace(64, 48)
    size = (96, 72)
    a = np.deg2rad(6)
    H_true = np.array([[1.3 * np.cos(a), -1.3 * np.sin(a), 9.0], [1.3 * np.sin(a), 1.3 * np.cos(a), 2.0],
                       [2e-4, 1e-4, 1.0]])
    v, u = np.mgrid[0:72, 0:96]
    disc = (u - 48.0) ** 2 + (v - 36.0) ** 2 < 14.0 ** 2
    ref = tmp_path / "ref"
    write_photo_folder(ref, *photo_frames(cs, H_true, size))
    obj = tmp_path / "obj"
    write_photo_folder(obj, *photo_frames(cs, H_true, size, shift=(4.0, -3.0), region=disc, gain=0.8))

    res = CliRunner().invoke(main, ["decode-graycode", str(obj), "--reference", str(ref), "--out",
                                    str(tmp_path / "dec")])
    assert res.exit_code == 0, res.output
    assert "screen map from" in res.output and "rms" in res.output
    m = decode_folder(obj, reference=ref)
    assert m.screen.rms_px < 0.6 and m.screen.inlier_fraction > 0.99
    iou = (m.mask & disc).sum() / (m.mask | disc).sum()
    assert iou > 0.95
    inside = m.mask & disc & m.valid
    err = m.flow[inside] - [4.0, -3.0]
    epe = np.linalg.norm(err, axis=-1)
    # integer texels of 1.3 px: uniform +-0.65 px per axis, so EPE median 0.52 px is the quantisation limit
    assert np.median(epe) < 0.6 and np.percentile(epe, 95) < 1.0
    assert np.abs(err.mean(0)).max() < 0.1          # and no bias
    assert np.allclose(np.median(m.rho[inside]), 0.8, atol=0.01)
    # pixels beyond the monitor's edge have no calibration: invalid, not background
    on_screen = cv2.perspectiveTransform(np.stack([u, v], -1).reshape(-1, 1, 2).astype(np.float64),
                                         np.linalg.inv(H_true)).reshape(72, 96, 2)
    off = (on_screen < -1).any(-1) | (on_screen[..., 0] > 64) | (on_screen[..., 1] > 48)
    assert off.sum() > 500 and not m.valid[off].any() and not m.mask[off].any()
    # without the reference, the code space is mistaken for image pixels
    naive = decode_folder(obj)
    assert np.median(np.linalg.norm(naive.flow[inside] - [4.0, -3.0], axis=-1)) > 5.0


def test_reference_that_is_not_one_homography_is_refused(tmp_path):
    """The monitor moved halfway through the reference capture (two different views in one folder): refused
    with one line naming the reference manifest, and nothing is written."""
    cs = CodeSpace(64, 48)
    H1 = np.array([[1.3, 0, 9.0], [0, 1.3, 2.0], [0, 0, 1.0]])
    H2 = np.array([[1.3, 0, 14.0], [0, 1.3, 6.0], [0, 0, 1.0]])
    man, f1 = photo_frames(cs, H1, (96, 72))
    _, f2 = photo_frames(cs, H2, (96, 72))
    half = np.arange(96) >= 48
    frames = {k: np.where(half[None, :, None], f2[k], f1[k]) for k in f1}
    write_photo_folder(tmp_path / "ref", man, frames)
    write_photo_folder(tmp_path / "obj", man, f1)
    res = CliRunner().invoke(main, ["decode-graycode", str(tmp_path / "obj"), "--reference",
                                    str(tmp_path / "ref"), "--out", str(tmp_path / "dec")])
    assert res.exit_code == 2
    assert str(tmp_path / "ref" / "manifest.json") in res.output and "not one homography" in res.output
    assert not (tmp_path / "dec").exists()
    # a reference of another code space
    other, f3 = photo_frames(CodeSpace(32, 48), H1, (96, 72))
    write_photo_folder(tmp_path / "ref32", other, f3)
    res = CliRunner().invoke(main, ["decode-graycode", str(tmp_path / "obj"), "--reference", str(tmp_path / "ref32")])
    assert res.exit_code == 2 and "code space differs" in res.output


def test_reference_fit_accepts_coarse_texels():
    """4 px texels (a coarse pattern on a big monitor): RANSAC's inlier distance grows with the texel size, so the
    fit holds and the object-free capture decodes to zero flow within the quantisation of the texels."""
    from matting_render.matte.decode import fit_screen_map
    cs = CodeSpace(24, 18)
    H_true = np.array([[4.0, 0.2, 0.3], [-0.1, 4.0, 0.6], [0, 0, 1.0]])
    man, frames = photo_frames(cs, H_true, (92, 70))
    screen = fit_screen_map(man, frames)
    assert screen.inlier_fraction > 0.95 and screen.rms_px < 0.5 + 0.41 * 4
    m = decode(man, frames, reference=screen)
    inner = screen.trusted
    assert inner.mean() > 0.8 and not m.mask[inner].any()
    cx, cy = np.meshgrid([0, 12, 23], [0, 9, 17])   # texels across the screen land within 0.5 px of the truth
    qx, qy = screen.to_image(cx, cy)
    tx, ty, w = np.einsum("ij,jab->iab", H_true, np.stack([cx, cy, np.ones_like(cx)]))
    tx, ty = tx / w, ty / w
    assert np.hypot(qx - tx, qy - ty).max() < 0.5


# --- camera noise (issue 12): the scenes of bench/decode_noise.py, point-sampled as synth_frames does ----------
NW, NH = 160, 120


def lens_flow(texel: float):
    """Flow of a smooth lens seen against the monitor, plus a shift: texels `texel` px wide in the image (2: a 2x
    magnifier), about 5 px of warp; at texel 1 a strip of the view lands past the monitor's edge."""
    def flow(u, v):
        du, dv = 2.5 * np.sin(v / 17.0) + 0.02 * (u - 80), 2.0 * np.cos(u / 13.0) - 0.015 * (v - 60)
        return np.stack([(u - 80) * (1 / texel - 1) + 2.6 + du / texel,
                         (v - 60) * (1 / texel - 1) - 1.8 + dv / texel], -1)
    return flow


def noisy_capture(texel: float, blur: float, noise: float, captures: int = 1, seed: int = 0):
    """(manifest, frames, truth flow, lit, far): 160x120 monitor patterns (subpixel 1, margin 0, one pattern per
    frame) through lens_flow, a dark disc (no screen), Gaussian blur, then per capture noise, clipping and 8 bits
    (`captures` of each pattern frame, one white and one black).
    lit: the pixel centre sees the screen; far: 3 px or more from any pixel that does."""
    import cv2
    cs, pad = CodeSpace(NW, NH), 8
    v, u = np.mgrid[-pad:NH + pad, -pad:NW + pad].astype(np.float64)
    flow = lens_flow(texel)(u, v)
    man, clean = synth_frames(cs, False, flow, roi=[-pad, -pad, NW + pad, NH + pad])
    disc = ((u - 110.0) ** 2 + (v - 64.0) ** 2 < 16.0 ** 2)[..., None]
    q = np.stack([u, v], -1) + flow
    lit = ((q > -0.5) & (q < [NW - 0.5, NH - 0.5])).all(-1) & ~disc[..., 0]
    man["roi"] = [0, 0, NW, NH]
    rng = np.random.default_rng(seed)
    crop = (slice(pad, pad + NH), slice(pad, pad + NW))
    frames = {}

    def shots(name, img, n):
        img = cv2.GaussianBlur(np.where(disc, 0.0, img).astype(np.float32), (0, 0), blur)[crop]
        names = [name] if n == 1 else [f"{i}_{name}" for i in range(n)]
        for k in names:
            frames[k] = np.rint(np.clip(img + rng.normal(0, noise, img.shape), 0, 1) * 255).astype(np.float32) / 255
        return names[0] if n == 1 else names

    for fr in man["frames"]:
        fr["file"] = shots(fr["file"], clean[fr["file"]], captures)
    # white and black captured once (the manifest schema takes lists for pattern frames only)
    man["white"], man["black"] = shots("white.exr", clean["white.exr"], 1), shots("black.exr", clean["black.exr"], 1)
    if captures > 1:
        man["captures"] = captures
    lit = lit[crop]
    far = cv2.distanceTransform((~lit).astype(np.uint8), cv2.DIST_L2, 5) >= 3
    return man, frames, flow[crop], lit, far


def noisy_scores(man, frames, flow, lit, far):
    """(coverage of the lit pixels, valid-but-wrong (> 1 px) fraction of all pixels, valid off-screen pixels)."""
    m = decode(man, frames, mask=np.ones((NH, NW), bool))
    wrong = m.valid & (np.linalg.norm(m.flow - flow, axis=-1) > 1.0)
    return (m.valid & lit).sum() / lit.sum(), wrong.mean(), int(m.valid[far].sum())


@pytest.mark.parametrize("noise, texel, floor", [(0.05, 2, 0.75), (0.15, 2, 0.2), (0.15, 1, 0.0)])
def test_noisy_blurred_capture_is_valid_only_where_right(noise, texel, floor):
    """Blur sigma 1.5 px, 8-bit noise: at most 0.1 % of all pixels valid but more than 1 px wrong (the contrast
    test alone: 0.3-9 %, bench/decode_noise.py), coverage above the floor (docs/RENDERING.md, "Decoding under
    camera noise"; 1-px texels are blurred out at 1.5 px: no coverage, but nothing wrong either), and pixels
    that see no screen invalid."""
    coverage, wrong, off = noisy_scores(*noisy_capture(texel, 1.5, noise))
    assert wrong <= 0.001, f"{100 * wrong:.3f} % valid but wrong"
    assert coverage >= floor, f"coverage {100 * coverage:.1f} %"
    assert off == 0


def test_three_captures_decode_better_than_one():
    """`captures: 3` (each frame's "file" lists 3 names, averaged): more coverage, still nothing wrong."""
    one = noisy_scores(*noisy_capture(2, 1.5, 0.15))
    three = noisy_scores(*noisy_capture(2, 1.5, 0.15, captures=3))
    assert three[0] >= one[0] + 0.3, (one, three)
    assert three[1] <= 0.001 and three[2] == 0


def test_captures_in_a_frame_folder(tmp_path):
    """A folder whose pattern frames list 3 files each decodes as the same frames in memory; a frame listing a
    number of files other than 1 or `captures` is one InputError naming the entry."""
    import json

    from matting_render.errors import InputError
    from matting_render.io import write_png
    man, frames, *_ = noisy_capture(2, 1.0, 0.1, captures=3)
    for name, img in frames.items():
        write_png(tmp_path / name.replace(".exr", ".png"), np.rint(img * 255).astype(np.uint8))
    folder_man = json.loads(json.dumps(man).replace(".exr", ".png"))
    (tmp_path / "manifest.json").write_text(json.dumps(folder_man))
    a, b = decode_folder(tmp_path), decode(man, frames)
    assert b.valid.mean() > 0.5 and np.array_equal(a.valid, b.valid) and np.array_equal(a.flow, b.flow)
    man["frames"][2]["file"] = man["frames"][2]["file"][:2]
    with pytest.raises(InputError, match=r"frames\[2\]\.file"):
        decode(man, frames)


def test_clean_frames_have_zero_noise_and_decode_as_before():
    """Exact frames: the noise estimate is 0 (not NaN), so the contrast floor alone decides and flow that jumps
    anywhere (random landing points) stays valid: the neighbourhood check only second-guesses noisy bits."""
    from matting_render.matte.decode import bit_noise
    cs = CodeSpace(40, 30, margin=4)
    rng = np.random.default_rng(3)
    v, u = np.mgrid[0:30, 0:40]
    flow = np.stack([cs.landing(rng.integers(0, cs.cols, (30, 40))) - u,
                     cs.landing(rng.integers(0, cs.rows, (30, 40))) - v], -1)
    man, frames = synth_frames(cs, False, flow)
    pos = np.stack([frames[f["file"]][..., 0] for f in man["frames"][0::2]])
    neg = np.stack([frames[f["file"]][..., 0] for f in man["frames"][1::2]])
    sigma = bit_noise(pos, neg, np.ones_like(pos))
    assert np.isfinite(sigma).all() and sigma.max() == 0.0
    m = decode(man, frames, mask=np.ones((30, 40), bool))
    assert m.valid.all()
    np.testing.assert_allclose(m.flow, flow, atol=1e-5)


# --- every precision (issue 27, item 10): flow_coarse.exr and uncertainty.exr, docs/FORMATS.md -----------------
def beyond_precision(m, flow):
    """Decoded pixels whose landing point misses the truth by more than the stated precision on either axis."""
    return m.decoded & (np.abs(m.coarse_flow - flow) > m.precision).any(-1)


@pytest.mark.parametrize("texel, noise, floor", [(1, 0.05, 0.9), (1, 0.15, 0.6), (2, 0.1, 0.95)])
def test_blurred_capture_decodes_coarse_with_honest_precision(texel, noise, floor):
    """Blur 1.5 px leaves 1-px texels no valid pixel (their finest bit keeps 6 % of its contrast), but the bits
    above it give the landing point to a few px: most of the screen comes out at a stated precision of 4 px or
    better, at most 0.1 % of all pixels miss the truth by more than they state, nothing off-screen is decoded, and
    valid pixels keep their full decode."""
    man, frames, flow, lit, far = noisy_capture(texel, 1.5, noise)
    m = decode(man, frames, mask=np.ones((NH, NW), bool))
    at4 = m.decoded & lit & (m.precision.max(-1) <= 4.0)
    assert at4.sum() / lit.sum() >= floor, f"{100 * at4.sum() / lit.sum():.1f} % at <= 4 px"
    assert beyond_precision(m, flow).mean() <= 0.001, f"{100 * beyond_precision(m, flow).mean():.3f} %"
    assert not m.decoded[far].any()
    assert (m.decoded >= m.valid).all() and np.array_equal(m.coarse_flow[m.valid], m.flow[m.valid])
    assert (m.precision[m.decoded] >= 0.5).all() and not m.precision[~m.decoded].any()


def test_coarse_hull_of_a_free_bit_on_its_edge_is_two_cells():
    """Gray property: a bit read under the noise at its own edge, the bits below it sure, leaves the two
    neighbouring texels, not its whole block; a dead bit leaves its whole cell; a bit left free far from its edge
    (noise on a dim pixel), the span to its mirror image: wide, and said so."""
    from matting_render.matte.coarse import coarse_codes
    order = [("x", b) for b in (2, 1, 0)] + [("y", 0)]
    g = gray_encode(np.array([3, 4, 5, 1]))   # 3 | 4: bit 2's edge; the 5: bit 0 dead; 1: bit 2 free far off
    diff = np.stack([np.where((g >> b) & 1, 1.0, -1.0) for b in (2, 1, 0)] + [np.ones(4)])[:, None, :]
    sure = np.ones(diff.shape, bool)
    sure[0, 0, :2] = False            # texels 3 and 4 read with bit 2 under the noise
    sure[0, 0, 3] = False
    alive = np.ones(diff.shape, bool)
    alive[2, 0, 2] = False           # texel 5: bit 0 blurred out
    c = coarse_codes(order, diff, sure, alive, np.ones((1, 4), bool), {"x": 3, "y": 1}, {"x": 8, "y": 2})
    assert c.lo["x"][0].tolist() == [3, 3, 4, 1] and c.hi["x"][0].tolist() == [4, 4, 5, 6]
    assert c.half_width("x", 1.0)[0].tolist() == [2.0, 2.0, 2.0, 4.0] and c.decoded.all()


def test_exact_frames_state_half_a_texel_and_decode_as_before():
    """Renders: the coarse map is the valid one, bit for bit, at half a texel (1 / (2 subpixel) px); nothing is
    decoded where nothing is valid."""
    cs = CodeSpace(48, 36, subpixel=4, margin=8)
    v, u = np.mgrid[0:36, 0:48].astype(np.float64)
    flow = np.stack([3 * np.sin(v / 7.0), 2 * np.cos(u / 5.0)], -1)
    flow[:4] = 200.0   # rays that miss the screen: invalid
    man, frames = synth_frames(cs, True, flow)
    m = decode(man, frames, mask=np.ones((36, 48), bool))
    assert m.valid[4:].all() and not m.valid[:4].any()
    assert np.array_equal(m.decoded, m.valid) and np.array_equal(m.coarse_flow, m.flow)
    assert (m.precision[m.valid] == 0.125).all() and not m.precision[~m.valid].any()


def test_photos_through_a_reference_decode_coarse_with_honest_precision():
    """--reference: the object-free capture sharp enough to fit the screen map (blur 0.5 px), the capture with the
    object blurred 1.6 px (1.3-px texels: its finest bits unreadable) behind a disc that shifts the view by
    (4, -3) px. The disc still comes out, coarse, its precision through the homography honest except within 3 px
    of its rim, where the blur mixes two landing points."""
    import cv2

    from matting_render.matte.decode import fit_screen_map
    cs, size, a = CodeSpace(64, 48), (96, 72), np.deg2rad(6)
    H_true = np.array([[1.3 * np.cos(a), -1.3 * np.sin(a), 9.0], [1.3 * np.sin(a), 1.3 * np.cos(a), 2.0],
                       [2e-4, 1e-4, 1.0]])
    v, u = np.mgrid[0:72, 0:96]
    disc = (u - 48.0) ** 2 + (v - 36.0) ** 2 < 14.0 ** 2
    rng = np.random.default_rng(0)

    def shoot(frames, blur, noise):
        return {k: np.rint(np.clip(cv2.GaussianBlur(f, (0, 0), blur) + rng.normal(0, noise, f.shape), 0, 1)
                           * 255).astype(np.float32) / 255 for k, f in frames.items()}

    ref_man, ref_frames = photo_frames(cs, H_true, size)
    screen = fit_screen_map(ref_man, shoot(ref_frames, 0.5, 0.01))
    man, frames = photo_frames(cs, H_true, size, shift=(4.0, -3.0), region=disc, gain=0.8)
    m = decode(man, shoot(frames, 1.6, 0.05), reference=screen)
    truth = np.where(disc[..., None], [4.0, -3.0], 0.0)
    rim = (cv2.distanceTransform(disc.astype(np.uint8), cv2.DIST_L2, 5)
           + cv2.distanceTransform((~disc).astype(np.uint8), cv2.DIST_L2, 5)) < 3
    beyond = beyond_precision(m, truth)
    assert m.valid[disc].mean() < 0.3 and (m.decoded & disc & (m.precision.max(-1) <= 4)).sum() > 0.75 * disc.sum()
    assert not (beyond & ~rim).any() and beyond.mean() <= 0.002
    assert not m.decoded[~screen.trusted].any()


def test_a_reference_blurred_past_its_finest_bits_is_fitted_to_its_coarse_codes():
    """1-px texels, blur 1.5 px and noise 0.05 in both captures: no pixel of the reference is valid, so the screen
    map is fitted to the middles of its 2-texel hulls (rms within 0.5 px + 0.82 texel), and behind the disc that
    shifts the view by (4, -3) px most pixels come out at <= 4 px, honest off the rim."""
    import cv2

    from matting_render.matte.decode import fit_screen_map
    cs, size, a = CodeSpace(96, 72), (110, 84), np.deg2rad(4)
    H_true = np.array([[np.cos(a), -np.sin(a), 9.0], [np.sin(a), np.cos(a), 5.0], [1e-4, 5e-5, 1.0]])
    v, u = np.mgrid[0:84, 0:110]
    disc = (u - 55.0) ** 2 + (v - 42.0) ** 2 < 16.0 ** 2
    rng = np.random.default_rng(0)

    def shoot(frames):
        return {k: np.rint(np.clip(cv2.GaussianBlur(f, (0, 0), 1.5) + rng.normal(0, 0.05, f.shape), 0, 1)
                           * 255).astype(np.float32) / 255 for k, f in frames.items()}

    ref_man, ref_frames = photo_frames(cs, H_true, size)
    screen = fit_screen_map(ref_man, shoot(ref_frames))
    assert screen.inlier_fraction > 0.95 and screen.rms_px < 0.5 + 0.82 and screen.trusted.mean() > 0.6
    man, frames = photo_frames(cs, H_true, size, shift=(4.0, -3.0), region=disc, gain=0.8)
    m = decode(man, shoot(frames), reference=screen)
    rim = (cv2.distanceTransform(disc.astype(np.uint8), cv2.DIST_L2, 5)
           + cv2.distanceTransform((~disc).astype(np.uint8), cv2.DIST_L2, 5)) < 3
    beyond = beyond_precision(m, np.where(disc[..., None], [4.0, -3.0], 0.0))
    assert not m.valid[disc].any() and (m.decoded & disc & (m.precision.max(-1) <= 4)).sum() > 0.9 * disc.sum()
    assert not (beyond & ~rim).any() and beyond.mean() <= 0.002


def test_decode_command_writes_the_coarse_flow_and_its_uncertainty(tmp_path):
    """Through the command line: flow_coarse.exr and uncertainty.exr beside flow.exr, as decode gives them (EXRs
    that OpenCV reads); a corrupt frame is one line naming it, exit 2, no traceback, nothing written."""
    import json
    import subprocess
    import sys
    from pathlib import Path

    from matting_render.io import read_flow_exr, write_png
    man, frames, *_ = noisy_capture(1, 1.5, 0.05)
    for name, img in frames.items():
        write_png(tmp_path / name.replace(".exr", ".png"), np.rint(img * 255).astype(np.uint8))
    (tmp_path / "manifest.json").write_text(json.dumps(man).replace(".exr", ".png"))
    repo = Path(__file__).resolve().parent.parent

    def run(*args):
        return subprocess.run([sys.executable, "-m", "matting_render.cli", "decode-graycode", *map(str, args)],
                              capture_output=True, text=True, cwd=repo)

    r = run(tmp_path, "--out", tmp_path / "dec")
    assert r.returncode == 0, r.stderr[-2000:]
    assert "flow_coarse.exr" in r.stdout and "uncertainty.exr" in r.stdout
    m = decode_folder(tmp_path)
    flow, decoded = read_flow_exr(tmp_path / "dec" / "flow_coarse.exr")
    prec, decoded2 = read_flow_exr(tmp_path / "dec" / "uncertainty.exr")
    assert np.array_equal(decoded, m.decoded) and np.array_equal(decoded2, m.decoded) and m.decoded.mean() > 0.9
    assert np.array_equal(flow, m.coarse_flow) and np.array_equal(prec, m.precision)
    (tmp_path / "code_004.png").write_bytes(b"not a png at all")
    r = run(tmp_path, "--out", tmp_path / "dec2")
    lines = [x for x in r.stderr.splitlines() if x.strip()]
    assert r.returncode == 2 and len(lines) == 1 and "code_004.png" in lines[0] and "Traceback" not in r.stderr
    assert not (tmp_path / "dec2").exists()
