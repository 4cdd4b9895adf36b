"""Flow pictures: the Middlebury colour wheel's colours, white for zero flow, black for invalid, the legend."""
import numpy as np

from matting_render.matte.flowviz import colorwheel, flow_to_color, wheel_legend


def _colour(u, v, max_flow=1.0):
    return flow_to_color(np.array([[[u, v]]], np.float64), max_flow=max_flow)[0, 0].astype(int)


def test_wheel_has_the_55_middlebury_hues():
    w = colorwheel()
    assert w.shape == (55, 3)
    assert w[0].tolist() == [255, 0, 0] and w[15].tolist() == [255, 255, 0] and w[21].tolist() == [0, 255, 0]
    assert w[25].tolist() == [0, 255, 255] and w[36].tolist() == [0, 0, 255] and w[49].tolist() == [255, 0, 255]


def test_directions_magnitudes_and_invalid_pixels():
    assert _colour(0.0, 0.0).tolist() == [255, 255, 255]           # no flow: white
    right, left = _colour(1.0, 0.0), _colour(-1.0, 0.0)
    assert right[0] == 255 and right[1] == 0 and right[2] < 60         # +x: red (end of the magenta-red arc)
    assert left[0] == 0 and left[2] == 255 and 190 < left[1] < 230      # -x: between cyan and blue
    half = _colour(0.5, 0.0)
    assert np.allclose(half, (255 + right) / 2, atol=1)                 # saturation grows linearly with |flow|
    assert _colour(3.0, 0.0).tolist() == right.tolist()                 # clipped at max_flow
    img = flow_to_color(np.zeros((2, 2, 2)), valid=np.array([[True, False], [True, True]]))
    assert img[0, 1].tolist() == [0, 0, 0] and img[0, 0].tolist() == [255, 255, 255]
    # the default scale is the largest valid magnitude
    f = np.array([[[2.0, 0.0], [100.0, 0.0]]])
    assert flow_to_color(f, valid=np.array([[True, False]]))[0, 0].tolist() == right.tolist()


def test_legend_is_the_wheel_on_a_disc():
    leg = wheel_legend(65)
    assert leg.shape == (65, 65, 3) and leg[32, 32].tolist() == [255, 255, 255]
    assert leg[0, 0].tolist() == [255, 255, 255]                        # outside the disc
    assert leg[32, 64].tolist() == _colour(1.0, 0.0).tolist()           # rim, +x
    assert leg[32, 0].tolist() == _colour(-1.0, 0.0).tolist()           # rim, -x
