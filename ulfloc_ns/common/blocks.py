"""Similarity matrices in blocks of rows: matching a query never holds a whole [N,M] matrix (on a GPU,
several queries are in flight at once; on a CPU, blocks that stay in cache are faster than whole passes)."""

BLOCK = 1 << 21
"""Elements of a similarity matrix computed at a time (8 MB in float32)."""


def block_rows(row_elements: int, block: int = BLOCK) -> int:
    """Rows per block when one row holds `row_elements` elements (at least one row)."""
    return max(1, block // max(1, row_elements))
