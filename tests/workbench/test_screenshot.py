"""workbench.screenshot's picture checks and record checks (the browser part runs in
``python -m workbench.screenshot``; tests/workbench/test_browser.py covers a real browser)."""
from types import SimpleNamespace

import numpy as np
import pytest

from workbench.screenshot import changed_mask, color_pixels, drawn_record_checks, green_pixels, magenta_pixels


def bgr(rgb, shape=(4, 5)):
    return np.tile(np.asarray(rgb, np.uint8)[::-1], (*shape, 1))


def test_colour_counters():
    img = bgr((255, 255, 255))
    img[0, :3] = (255, 0, 255)[::-1]          # magenta measured arrow
    img[1, :2] = (80, 200, 100)[::-1]         # the chosen chunk as the browser shades it
    img[2, 0] = (0, 190, 90)[::-1]
    img[3, 0] = (140, 40, 100)[::-1]          # magenta seen through the see-through object
    img[3, 1] = (255, 190, 0)[::-1]           # onset yellow: not magenta
    assert magenta_pixels(img) == 4
    assert green_pixels(img) == 3
    assert color_pixels(img, (255, 255, 255), tol=0) == 20 - 8
    assert color_pixels(img, (0, 200, 80), tol=30) == 1


def test_changed_mask():
    a = bgr((100, 100, 100))
    b = a.copy()
    b[1, 1] = (100, 100, 180)
    b[2, 2] = (110, 110, 110)                 # below the threshold
    m = changed_mask(a, b)
    assert m.shape == (4, 5) and m.sum() == 1 and m[1, 1]


def test_drawn_record_checks():
    rec = object()
    arrows = [SimpleNamespace(count=2), SimpleNamespace(count=0)]
    ok = SimpleNamespace(last_record=rec, _drawn_record=rec,
                         chunks=SimpleNamespace(chosen=SimpleNamespace(visible=True)),
                         predicted=SimpleNamespace(arrows=arrows))
    assert drawn_record_checks(ok) == []
    bad = SimpleNamespace(last_record=rec, _drawn_record=None,
                          chunks=SimpleNamespace(chosen=SimpleNamespace(visible=False)),
                          predicted=SimpleNamespace(arrows=[SimpleNamespace(count=0)]))
    assert len(drawn_record_checks(bad)) == 3
    assert drawn_record_checks(SimpleNamespace(last_record=None)) == []


def test_the_close_up_inset_sits_in_the_lower_left_corner_without_the_panel():
    from workbench.screenshot import with_inset
    wide = bgr((255, 255, 255), shape=(768, 1024))
    close = bgr((0, 0, 200), shape=(768, 1024))
    close[:, 684:] = (255, 0, 255)[::-1]                      # Viser's panel: cut off
    out = with_inset(wide, close, scale=0.4, panel_px=340, margin=12)
    assert out.shape == wide.shape and (wide == 255).all()    # the wide picture itself is left alone
    blue = color_pixels(out, (0, 0, 200), tol=0)
    assert blue == 410 * 308                                  # 0.4 of the width, the picture's aspect ratio
    assert color_pixels(out, (255, 0, 255), tol=0) == 0
    assert (out[768 - 12 - 308:768 - 12, 12:12 + 410] == close[0, 0]).all()
    assert (out[:768 - 12 - 308 - 2] == 255).all() and (out[:, 12 + 410 + 2:] == 255).all()
    with pytest.raises(ValueError, match="with_inset"):
        with_inset(wide, close[:10])
