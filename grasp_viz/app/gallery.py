"""The gallery: a page of the images under the tab's filter as thumbnails (GTs and top-1
drawn, correct or wrong, the failure's cause named), sorted by a chosen key; a click on one
opens it. It is a mode of Browse (the filter is Browse's), switched by "Show thumbnails".

The page is one picture in the scene, in place of the image (``gallery.mosaic``): the side
panel's images have no click events, a scene image has. It is resent only when what it shows
changed (the page's ids, their results, the sort), not on each of the scorer's redraws.
"""

from __future__ import annotations

import numpy as np

from grasp_viz.app.panel import Frame, Panel, Tab
from grasp_viz.app.scene import ray_to_pixel
from grasp_viz.cornell import CornellFormatError
from grasp_viz.gallery import COLUMNS, ROWS, SORT_KEYS, mosaic, page_count, sort_ids, thumbnail, tile_at

PER_PAGE = COLUMNS * ROWS


class GalleryPanel(Panel):
    def build(self, tab: Tab) -> None:
        app, gui, view, h, cid = self.app, tab.client.gui, tab.view, tab.handles, tab.id
        with gui.add_folder("Gallery", expand_by_default=False):
            h["gallery"] = app.control(cid, gui.add_checkbox("Show thumbnails", view.gallery),
                                       lambda v: setattr(view, "gallery", v))
            app.control(cid, gui.add_dropdown("Sort by", SORT_KEYS, initial_value=view.gallery_sort),
                        lambda v: self.set_sort(view, v))
            app.buttons(cid, gui.add_button_group("Page", ("◀ previous", "next ▶")),
                        {"◀ previous": lambda c: self.turn(c, -1), "next ▶": lambda c: self.turn(c, 1)})
            h["gallery_page"] = gui.add_markdown("Tick **Show thumbnails** for a page of the images under "
                                                 "Browse's filter.")

    def set_sort(self, view, value: str) -> None:
        view.gallery_sort, view.gallery_page = value, 0

    def turn(self, client_id: int, delta: int) -> None:
        self.app.tabs[client_id].view.gallery_page += delta  # wrapped by render, which knows the count
        self.app.mark(client_id)

    def render(self, tab: Tab) -> None:
        """Draw the tab's page in place of the image (called by the render loop while the
        gallery is on, instead of the image and its overlays)."""
        app, session, view = self.app, self.app.session, tab.view
        results = session.results()
        ids = sort_ids(app.shown_ids(view), results, view.gallery_sort)
        pages = page_count(len(ids), PER_PAGE)
        view.gallery_page %= pages
        page = ids[view.gallery_page * PER_PAGE:(view.gallery_page + 1) * PER_PAGE]
        tab.handles["gallery_page"].content = (
            f"Page **{view.gallery_page + 1} / {pages}**: {len(ids)} images under '{view.filter}', sorted by "
            f"{view.gallery_sort}. Click a thumbnail to open it in Browse."
            + ("" if ids else "\n\nNo image under this filter yet (failures appear as they are scored)."))
        state = (tuple(page), view.gallery_sort, view.jaccard_threshold, view.angle_threshold,
                 tuple(_shown(results.get(id)) for id in page), tuple(session.revision(id) for id in page))
        if state == tab.gallery_state:
            return
        tiles = [self._tile(id, results.get(id), view) for id in page]
        picture = mosaic(tiles)
        with tab.client.atomic():
            app.clear(tab)
            h, w = picture.shape[:2]
            node = tab.client.scene.add_image("/gallery", picture, w, h, position=(w / 2 - 0.5, h / 2 - 0.5, 0.0))
            node.on_click(app.guarded(tab.id, "a click on the gallery", lambda event: self.click(tab, event)))
            if tab.size != (h, w):
                tab.size = (h, w)
                app.reset_camera(tab)
        tab.gallery, tab.gallery_state = page, state

    def _tile(self, id: str, result, view) -> np.ndarray:
        session = self.app.session
        try:
            image = session.image(id)
        except CornellFormatError:
            return thumbnail(np.zeros((480, 640, 3), np.uint8), None, None, False, f"{id} · unreadable")
        gts = session.entry(id).pos
        if result is None:
            return thumbnail(image, gts, None, False, f"{id} · scoring…")
        correct = result.correct(view.jaccard_threshold, view.angle_threshold)
        cause = None if correct or gts is None else result.cause(view.jaccard_threshold, view.angle_threshold)
        caption = f"{id} · {result.score:.2f}" + (f" · {cause.kind}" if cause is not None else "")
        return thumbnail(image, gts, result.top1, correct, caption)

    def click(self, tab: Tab, event) -> None:
        pixel = ray_to_pixel(event.ray_origin, event.ray_direction)
        index = None if pixel is None else tile_at(pixel, len(tab.gallery))
        if index is None:
            return
        tab.view.gallery = False
        tab.handles["gallery"].value = False
        self.app.browse.open(tab.id, tab.gallery[index])

    def leave(self, tab: Tab) -> None:
        """Back to the image: the page goes and the image is drawn again on the next render."""
        if tab.gallery_state is not None:
            tab.client.scene.remove_by_name("/gallery")
            tab.gallery, tab.gallery_state = [], None

    def draw(self, tab: Tab, frame: Frame) -> None:
        self.leave(tab)


def _shown(result) -> tuple:
    """What a thumbnail shows of a result: its top-1 and score (``None``: not scored yet)."""
    return None if result is None else (None if result.top1 is None else tuple(result.top1), result.score)
