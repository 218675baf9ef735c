"""The desktop application (PySide6 and pyqtgraph): a thin view over :mod:`openmocap.session`.

Only this package imports Qt; everything the window does goes through a
:class:`~openmocap.session.Session`, which tests drive without a display.
"""
