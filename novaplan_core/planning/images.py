"""The flow image and the grid image the rollout ranking looks at (as the paper draws them)."""

from __future__ import annotations

import cv2
import numpy as np

from novaplan_core.perception.tracking import Tracks2D

CYAN = (0, 255, 255)
YELLOW = (255, 230, 0)


def _rainbow(k: int, n: int) -> tuple[int, int, int]:
    hue = np.array([[[int(170 * k / max(1, n - 1)), 255, 255]]], dtype=np.uint8)
    r, g, b = cv2.cvtColor(hue, cv2.COLOR_HSV2RGB)[0, 0]
    return int(r), int(g), int(b)


def flow_image(first_frame: np.ndarray, tracks: Tracks2D, max_tracks: int = 48, seed: int = 0) -> np.ndarray:
    """2D tracks drawn over the first frame, coloured by time (red early -> blue late)."""
    img = first_frame.copy()
    T, n, _ = tracks.uv.shape
    rng = np.random.default_rng(seed)
    pick: np.ndarray = rng.choice(n, size=min(n, max_tracks), replace=False) if n else np.zeros(0, dtype=int)
    colours = [_rainbow(t, T) for t in range(T)]  # one per frame, not per drawn segment
    for i in pick:
        for t in range(1, T):
            if tracks.visible[t, i] and tracks.visible[t - 1, i]:
                a = tuple(int(x) for x in np.rint(tracks.uv[t - 1, i]))
                b = tuple(int(x) for x in np.rint(tracks.uv[t, i]))
                cv2.line(img, a, b, colours[t], 2, cv2.LINE_AA)
        last = np.flatnonzero(tracks.visible[:, i])
        if last.size:
            c = tuple(int(x) for x in np.rint(tracks.uv[last[-1], i]))
            cv2.circle(img, c, 3, (255, 255, 255), -1, cv2.LINE_AA)
    return img


def grid_image(
    flow_images: list[np.ndarray], final_frames: list[np.ndarray], ids: list[int], *,
    columns: int = 4, tile_width: int = 320, captions: list[str] | None = None,
) -> np.ndarray:
    """Tiles of (flow image on top, cyan divider, final frame below), each labelled 'ID: k'.

    Args:
        flow_images: per candidate, (H, W, 3) uint8.
        final_frames: per candidate, the rollout's last frame (H, W, 3) uint8.
        ids: the candidates' zero-based ids (the labels).
        captions: optional extra text per tile (e.g. the score) for display only.
    """
    if not (len(flow_images) == len(final_frames) == len(ids)) or not ids:
        raise ValueError(
            f"grid_image needs equal, non-empty lists; got {len(flow_images)} flow images, "
            f"{len(final_frames)} final frames, {len(ids)} ids"
        )
    h, w = flow_images[0].shape[:2]
    th = int(round(h * tile_width / w))
    divider = 4
    tiles = []
    for k, (fi, ff, cid) in enumerate(zip(flow_images, final_frames, ids)):
        top = cv2.resize(fi, (tile_width, th), interpolation=cv2.INTER_AREA)
        bottom = cv2.resize(ff, (tile_width, th), interpolation=cv2.INTER_AREA)
        line = np.zeros((divider, tile_width, 3), np.uint8)
        line[:] = CYAN
        tile = np.concatenate([top, line, bottom], axis=0)
        cv2.putText(tile, f"ID: {cid}", (8, 28), cv2.FONT_HERSHEY_SIMPLEX, 0.8, (0, 0, 0), 4, cv2.LINE_AA)
        cv2.putText(tile, f"ID: {cid}", (8, 28), cv2.FONT_HERSHEY_SIMPLEX, 0.8, YELLOW, 2, cv2.LINE_AA)
        if captions is not None:
            cv2.putText(tile, captions[k], (8, tile.shape[0] - 12), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 4, cv2.LINE_AA)
            cv2.putText(tile, captions[k], (8, tile.shape[0] - 12), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 1, cv2.LINE_AA)
        tiles.append(tile)
    cols = min(columns, len(tiles))
    rows = -(-len(tiles) // cols)
    pad = 6
    H = rows * tiles[0].shape[0] + (rows + 1) * pad
    W = cols * tile_width + (cols + 1) * pad
    grid = np.full((H, W, 3), 30, np.uint8)
    for k, tile in enumerate(tiles):
        r, c = divmod(k, cols)
        y = pad + r * (tile.shape[0] + pad)
        x = pad + c * (tile_width + pad)
        grid[y:y + tile.shape[0], x:x + tile_width] = tile
    return grid
