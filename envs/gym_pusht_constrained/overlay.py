"""The regions to avoid drawn over PushT's frames: translucent red shapes with a red outline."""

from __future__ import annotations

import math

import pygame

REGION_FILL = (230, 40, 40, 90)
REGION_EDGE = (200, 0, 0)


def region_sprite(region) -> tuple[pygame.Surface, tuple[int, int]]:
    """A translucent sprite of the region, cropped to its bounding box (cheap to blit every frame)."""
    (x0, y0), (x1, y1) = region.bounds()
    x0, y0 = int(math.floor(x0)) - 3, int(math.floor(y0)) - 3
    w, h = int(math.ceil(x1)) + 3 - x0, int(math.ceil(y1)) + 3 - y0
    surface = pygame.Surface((w, h), pygame.SRCALPHA)
    pts = [(p[0] - x0, p[1] - y0) for p in region.polygon(n_circle=64)]
    pygame.draw.polygon(surface, REGION_FILL, pts)
    pygame.draw.polygon(surface, REGION_EDGE + (255,), pts, width=3)
    return surface, (x0, y0)


class RegionOverlay:
    """Blits the sprites of a set of regions, rebuilding them only when the set changes."""

    def __init__(self):
        self._sprites: list[tuple[pygame.Surface, tuple[int, int]]] = []
        self._regions = None

    def draw(self, screen: pygame.Surface, regions) -> None:
        if self._regions != regions:
            self._sprites = [region_sprite(r) for r in regions]
            self._regions = regions
        for surface, topleft in self._sprites:
            screen.blit(surface, topleft)
