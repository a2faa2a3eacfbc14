"""Figure helpers shared by the plots (headless-safe: nothing here opens a window)."""

from .._io import save_figure


class _Pyplot:
    """``matplotlib.pyplot``, imported on first use: importing phadapt (every command
    and script) should not pay for matplotlib until something is drawn."""

    def __getattr__(self, name):
        import matplotlib.pyplot

        return getattr(matplotlib.pyplot, name)


plt = _Pyplot()


def figure(ax=None, figsize=(7, 3.8)):
    """``(fig, ax)``: a new figure, or the figure of the given `ax`."""
    if ax is None:
        fig, ax = plt.subplots(figsize=figsize, constrained_layout=True)
        return fig, ax
    return ax.figure, ax


def save(fig, path) -> None:
    """Save `fig` to `path` atomically (written to a temporary file, then renamed) and close
    it.

    **Arguments:**

    - `fig`: a matplotlib ``Figure``.
    - `path`: the file; its suffix picks the format.

    **Returns:** `None`.
    """
    save_figure(fig, path)
