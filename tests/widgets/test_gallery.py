"""Keyframe gallery clicks and the blend explorer (pad and sliders), with exports."""
import numpy as np
import pytest
import traitlets

from meshup_nb.keyframes import BlendSpace
from meshup_nb.widgets import BlendExplorer, KeyframeGallery, caption


def test_captions_name_the_weights():
    assert caption(["cube", "cone"], [0.5, 0.5]) == "cube 0.50 · cone 0.50"
    assert caption(["cube", "cone"], [0.0, 1.0]) == "cone 1.00"
    assert caption(["cube", "cone"], [0.0, 0.0]) == "source"


def test_clicking_a_thumbnail_shows_that_keyframe(recorder, sphere, keyframes3):
    W, Vk, _ = keyframes3
    gallery = KeyframeGallery(recorder, Vk, W, sphere.faces, ["cube", "cone", "star"], thumb_size=32)
    grid = gallery.widget
    assert len(grid.children) == 4
    image, button = grid.children[2].children
    assert len(image.value) > 100 and image.value[:4] == b"\x89PNG"
    assert button.description == "star 1.00"
    button.click()
    assert gallery.selected == 2 and button.button_style == "info"
    np.testing.assert_array_equal(recorder.vertices, Vk[2])
    assert recorder.names()[-2:] == ["set_positions", "refresh"]
    with pytest.raises(IndexError, match="4 keyframes"):
        gallery.select(4)


def test_thumbnails_differ_between_keyframes(recorder, sphere, keyframes3):
    W, Vk, _ = keyframes3
    grid = KeyframeGallery(recorder, Vk, W, sphere.faces, ["a", "b", "c"], thumb_size=32).widget
    pngs = {cell.children[0].value for cell in grid.children}
    assert len(pngs) == 4


def test_the_pad_drives_the_viewer_through_the_interpolation(recorder, sphere, keyframes3):
    W, Vk, space = keyframes3
    ex = BlendExplorer(recorder, space, ["cube", "cone", "star"], sphere.faces)
    assert ex.control == "pad" and ex.sliders is None
    ex.pad.weights = [1.0, 0.0, 0.0]  # as a click on the 'cube' corner would set it
    np.testing.assert_array_equal(recorder.vertices, Vk[0])  # exact at a keyframe
    w = [0.2, 0.5, 0.3]
    ex.pad.weights = w
    np.testing.assert_allclose(recorder.vertices, space.interpolate(w), rtol=0, atol=1e-6)
    np.testing.assert_allclose(ex.shown_weights, w, atol=1e-12)
    assert ex.updates >= 3  # the initial view plus two moves


def test_the_pad_projects_weights_back_onto_the_triangle(recorder, sphere, keyframes3):
    ex = BlendExplorer(recorder, keyframes3[2], ["a", "b", "c"], sphere.faces)
    ex.pad.weights = [2.0, -1.0, 2.0]
    assert ex.pad.weights == [0.5, 0.0, 0.5]
    with pytest.raises(traitlets.TraitError, match="3 finite weights"):
        ex.pad.weights = [0.5, 0.5]


def test_sliders_for_two_concepts_keep_the_keyframe_plane(recorder, sphere):
    V0 = sphere.vertices.astype(np.float32)
    space = BlendSpace(np.array([[1.0, 0], [0.5, 0.5], [0, 1.0]]), np.stack([V0 * 2, V0, V0 * 0.5]))
    ex = BlendExplorer(recorder, space, ["cube", "cone"], sphere.faces)
    assert ex.control == "sliders" and ex.sliders.total == "one"
    ex.sliders.sliders[0].value = 0.75  # a user drag; the other slider gives way
    assert ex.sliders.weights == [0.75, 0.25]
    np.testing.assert_allclose(recorder.vertices, V0 * 1.5, atol=1e-6)
    with pytest.raises(ValueError, match="three concepts"):
        BlendExplorer(recorder, space, ["cube", "cone"], sphere.faces, control="pad")


def test_export_button_writes_glb_and_gif(recorder, sphere, keyframes3, tmp_path):
    import pygltflib

    _, Vk, space = keyframes3
    ex = BlendExplorer(recorder, space, ["cube", "cone", "star"], sphere.faces, source=sphere,
                       out_dir=tmp_path, frames_per_leg=2)
    box = ex.widget
    kind, button = box.children[1].children
    kind.value = ("glb", "gif")
    button.click()
    assert set(ex.exports) == {"glb", "gif"}
    glb = pygltflib.GLTF2().load(str(ex.exports["glb"]))
    assert len(glb.meshes[0].primitives[0].targets) == len(Vk)
    assert glb.meshes[0].extras["targetNames"][0] == "cube 1.00"
    import imageio.v2 as imageio

    assert len(imageio.mimread(ex.exports["gif"])) == 2 * len(Vk)
    assert "blend_space.glb" in box.children[2].value


def test_export_without_a_source_says_what_is_missing(recorder, sphere, keyframes3):
    ex = BlendExplorer(recorder, keyframes3[2], ["a", "b", "c"], sphere.faces)
    with pytest.raises(ValueError, match="source="):
        ex.export()


def test_a_drag_in_a_running_loop_previews_then_settles_to_the_full_mesh(recorder, sphere, keyframes3):
    import asyncio

    W, Vk, space = keyframes3
    ex = BlendExplorer(recorder, space, ["cube", "cone", "star"], sphere.faces, settle_after_s=0.01)

    async def drag():
        for w in ([0.6, 0.2, 0.2], [0.5, 0.3, 0.2], [0.4, 0.4, 0.2]):
            ex.pad.weights = w
        assert recorder.previewing  # moves come faster than the settle delay
        await asyncio.sleep(0.05)

    asyncio.run(drag())
    assert not recorder.previewing and recorder.names().count("settle") == 1  # one settle per pause
    np.testing.assert_allclose(recorder.vertices, space.interpolate([0.4, 0.4, 0.2]), atol=1e-6)


def test_without_an_event_loop_moves_draw_the_full_mesh(recorder, sphere, keyframes3):
    W, Vk, space = keyframes3
    ex = BlendExplorer(recorder, space, ["cube", "cone", "star"], sphere.faces)
    ex.pad.weights = [0.6, 0.2, 0.2]
    assert not recorder.previewing


def test_an_empty_gallery_fills_with_added_keyframes(recorder, sphere, keyframes3):
    W, Vk, _ = keyframes3
    recorder.set_mesh(sphere.vertices, sphere.faces)
    gallery = KeyframeGallery(recorder, np.empty((0, len(Vk[0]), 3)), np.empty((0, 3)), sphere.faces, ["a", "b", "c"],
                              thumb_size=32)
    assert len(gallery) == 0 and "no keyframes" in gallery.widget.children[0].value
    assert recorder.names() == ["set_mesh"]  # nothing to show yet: the viewer is left alone
    assert gallery.add(Vk[1], W[1]) == 0
    assert gallery.add(Vk[3], W[3], label="+5 steps") == 1
    grid = gallery.widget
    assert [cell.children[1].description for cell in grid.children] == ["b 1.00", "a 0.33 · b 0.33 · c 0.33 +5 steps"]
    grid.children[1].children[1].click()
    np.testing.assert_array_equal(recorder.vertices, Vk[3])
    with pytest.raises(ValueError, match="3 weights"):
        gallery.add(Vk[0], [1.0, 0.0])
    with pytest.raises(ValueError, match="must be \\(N,3\\)"):
        gallery.add(Vk[0][:5], W[0])
