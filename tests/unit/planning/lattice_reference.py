"""The exhaustive lattice reference the planning tests compare the kernels with (not a test module)."""

from __future__ import annotations

import heapq
import math

from marted.planning.lattice import DX, DY


def dijkstra(fwd, turn, cs, cd, turn_cost, start, goal):
    """Exhaustive reference over the same lattice, written independently of the kernel."""
    rows, cols = fwd.shape
    _sr, _sc, _sh = start
    gr, gc, gh = goal
    dist = {start: 0}
    heap = [(0, start)]
    done = set()
    while heap:
        d, (r, c, h) = heapq.heappop(heap)
        if (r, c, h) in done:
            continue
        done.add((r, c, h))
        if (r, c) == (gr, gc) and (gh < 0 or h == gh):
            return d
        succ = []
        dr, dc = int(DY[h]), int(DX[h])
        nr, nc = r + dr, c + dc
        if 0 <= nr < rows and 0 <= nc < cols and fwd[nr, nc]:
            if dr == 0 or dc == 0:
                succ.append(((nr, nc, h), int(cs[nr, nc])))
            elif fwd[r, nc] and fwd[nr, c]:
                succ.append(((nr, nc, h), int(cd[nr, nc])))
        if turn[r, c]:
            succ.append(((r, c, (h + 1) % 8), turn_cost))
            succ.append(((r, c, (h + 7) % 8), turn_cost))
        for state, w in succ:
            nd = d + w
            if nd < dist.get(state, math.inf):
                dist[state] = nd
                heapq.heappush(heap, (nd, state))
    return -1
