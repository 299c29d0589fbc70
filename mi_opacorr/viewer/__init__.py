"""``mi-opacorr view``: explore a volume in the browser.

:mod:`~mi_opacorr.viewer.state` validates what the page sends, :mod:`~mi_opacorr.viewer.renderer`
renders it (one volume, the camera and the transfer function as kernel inputs),
:mod:`~mi_opacorr.viewer.server` serves the page and the socket and owns the render thread;
the page is ``static/index.html`` (no CDN, no build step).
"""
