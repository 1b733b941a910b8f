"""One place for the five stages.  Each stage stays its own dock widget, but the
stages docked in a window sit as tabs of one panel, in pipeline order: a stage
opened from *Plugins ▸ napari-grain3d* joins the stages already open (and comes
on top), and *All stages* opens the five at once.

napari docks a widget after constructing it (the Plugins menu calls
``add_dock_widget`` without ``tabify``), so a stage cannot tab itself in from
its ``__init__``.  :func:`mark_stage` tags the widget and follows it: when its
dock lands in a main window, the stage is tabbed in just before the window
next lays itself out (an event filter on the window's ``LayoutRequest``), so
the window never lays out, nor grows for, a column of stacked docks.  Only Qt
is touched (no private napari attribute): a stage's dock is its widget's
parent, the window the dock's.

Limits: the stages are regrouped whenever a stage is docked anew, so a stage
the user dragged elsewhere goes back to the panel then (floating ones stay
floating); between dockings the user's arrangement is left alone.
"""

from __future__ import annotations

import weakref

from qtpy.QtCore import QEvent, QObject, Qt, QTimer
from qtpy.QtWidgets import QDockWidget, QLabel, QMainWindow, QTabBar, QVBoxLayout, QWidget

PLUGIN = "napari-grain3d"
STAGES = ("1. Views", "2. Fit atoms", "3. Network", "4. Reconstruct 3D", "5. Analyze")
STAGE_PROPERTY = "napari_grain3d_stage"
DOCK_WIDTH = 520            # px: the panel's width once the stages are tabbed


def _alive(obj) -> bool:
    """False once Qt has deleted the C++ object behind ``obj``."""
    try:
        obj.objectName()
    except RuntimeError:
        return False
    return True


def stage_of(dock) -> int | None:
    """The stage number (1–5) of a QDockWidget holding a stage, else None."""
    w = dock.widget()
    if w is None:
        return None
    for c in (w, *w.findChildren(QWidget)):
        v = c.property(STAGE_PROPERTY)
        if v is not None:
            return int(v)
    return None


def dock_of(native: QWidget) -> QDockWidget | None:
    """The QDockWidget that holds ``native`` (the nearest one up), if any."""
    p = native.parentWidget()
    while p is not None and not isinstance(p, QDockWidget):
        p = p.parentWidget()
    return p


def _closed(dock) -> bool:
    """Hidden on purpose (its menu entry unticked), not merely not shown yet:
    a dock napari has just added is hidden until the window lays it out."""
    return dock.isHidden() and dock.testAttribute(Qt.WidgetAttribute.WA_WState_ExplicitShowHide)


def stage_docks(window: QMainWindow) -> dict:
    """``{stage: dock}`` of the stages docked in ``window``, in stage order
    (floating ones and those taken out of the window left out)."""
    out = {}
    for dw in window.findChildren(QDockWidget):
        k = stage_of(dw)
        if k is not None and k not in out and dw.parentWidget() is window \
                and not dw.isFloating() \
                and window.dockWidgetArea(dw) != Qt.DockWidgetArea.NoDockWidgetArea:
            out[k] = dw
    return dict(sorted(out.items()))


def tab_groups(window: QMainWindow) -> list:
    """The window's tabbed dock groups as lists of tab titles, in tab order,
    as laid out (Qt updates its tab bars when it next lays the window out)."""
    return [[bar.tabText(i) for i in range(bar.count())]
            for bar in window.findChildren(QTabBar)
            if bar.count() and bar.parentWidget() is window and bar.isVisible()]


def arrange(window: QMainWindow, current: QDockWidget | None = None) -> dict:
    """Tab the docked stages of ``window`` into one panel in pipeline order,
    put ``current`` on top and give the panel a readable width.

    Parameters
    ----------
    window : the napari main window (a QMainWindow).
    current : the stage dock to show on top; the first open stage if None.

    Returns
    -------
    dict
        ``{stage number: dock}`` of the stages arranged.

    Notes
    -----
    The panel stays where the first open stage is.  Qt appends a dock tabbed
    into a group at its end and leaves one already in the group where it is,
    so each later stage is taken out of the layout and tabbed back in, in
    order: never beside another, which could make the window grow to fit a
    column of five docks.  A stage closed from its menu entry stays closed
    (and comes back in its place)."""
    docks = stage_docks(window)
    ordered = list(docks.values())
    if not ordered:
        return docks
    anchor = next((d for d in ordered if not _closed(d)), ordered[0])
    for dw in ordered:
        if dw is anchor:
            continue
        closed = _closed(dw)
        window.removeDockWidget(dw)          # out of the layout (and hidden) …
        window.tabifyDockWidget(anchor, dw)  # … and back in, as the group's last tab
        _keep_in(window, dw)
        if not closed:
            dw.show()
    for k, dw in docks.items():
        dw.setWindowTitle(STAGES[k - 1])     # the tab's text (napari's name adds the plugin's)
    window.resizeDocks([anchor], [min(DOCK_WIDTH, max(window.width() // 3, 300))],
                       Qt.Orientation.Horizontal)
    top = current if current in ordered and not _closed(current) else anchor
    _raise(top)
    # a new group's tab bar exists once the window is laid out: raise it again then
    top_ref, win_ref = weakref.ref(top), weakref.ref(window)
    QTimer.singleShot(0, lambda: (d := top_ref()) is not None and _raise(d))
    QTimer.singleShot(0, lambda: (w := win_ref()) is not None and _hide_stale_tab_bars(w))
    return docks


def _keep_in(window, dock):
    """Give the dock back to the window: PyQt hands a removed dock widget's
    ownership to Python (``removeDockWidget`` is ``TransferBack``), and
    ``tabifyDockWidget`` does not give it back."""
    try:
        from qtpy import sip

        if sip.ispyowned(dock):
            sip.transferto(dock, window)
    except (ImportError, AttributeError, TypeError):      # PySide: Qt keeps it
        pass


def _raise(dock):
    if _alive(dock):
        dock.show()
        dock.raise_()


def _hide_stale_tab_bars(window):
    """Qt can leave the tab bar of a group :func:`arrange` emptied shown (under
    the docks, with the old titles): hide any bar listing stage docks only
    that is not the bar of their one group."""
    if not _alive(window):
        return
    docks = stage_docks(window)
    titles = [STAGES[k - 1] for k, d in docks.items() if not _closed(d)]
    names = {d.objectName() for d in docks.values()} | set(STAGES)
    for bar in window.findChildren(QTabBar):
        texts = [bar.tabText(i) for i in range(bar.count())]
        if bar.parentWidget() is window and texts and texts != titles and set(texts) <= names:
            bar.hide()


# ------------------------------------------------------------ following a stage into its dock


class _BeforeLayout(QObject):
    """On a main window: runs what is queued just before the window handles
    its next ``LayoutRequest``, i.e. after napari has added a dock and before
    Qt lays the window out with it."""

    def __init__(self, window):
        super().__init__(window)
        self.queue = []

    def eventFilter(self, obj, event):          # noqa: N802 (Qt's name)
        if event.type() == QEvent.Type.LayoutRequest and self.queue:
            queue, self.queue = self.queue, []
            for fn in queue:
                fn()
        return False


def before_layout(window: QMainWindow, fn) -> None:
    """Run ``fn()`` once: just before ``window`` is next laid out, or from the
    event loop, whichever comes first (a window not shown is not laid out)."""
    filt = next((c for c in window.children() if isinstance(c, _BeforeLayout)), None)
    if filt is None:
        filt = _BeforeLayout(window)
        window.installEventFilter(filt)
    done = []

    def once():
        if not done:
            done.append(1)
            fn()

    filt.queue.append(once)
    QTimer.singleShot(0, once)


def _tab_in(native_ref):
    """Tab a stage in with the others, itself on top, if it is docked in a window."""
    native = native_ref()
    if native is None or not _alive(native):
        return
    dock = dock_of(native)
    if dock is not None and isinstance(dock.parentWidget(), QMainWindow):
        arrange(dock.parentWidget(), current=dock)


class _Follower(QObject):
    """Follows a stage's widget into the dock napari makes for it, and that
    dock into the window; then queues :func:`_tab_in` for before the window's
    next layout."""

    def __init__(self, native):
        super().__init__(native)
        self.native_ref = weakref.ref(native)
        self.docks = weakref.WeakSet()

    def eventFilter(self, obj, event):          # noqa: N802 (Qt's name)
        if event.type() == QEvent.Type.ParentChange:
            native = self.native_ref()
            dock = dock_of(native) if native is not None else None
            if dock is not None and dock not in self.docks:
                self.docks.add(dock)            # the dock, to see it land in the window
                dock.installEventFilter(self)
            if dock is not None and isinstance(dock.parentWidget(), QMainWindow) \
                    and (obj is dock or obj is native):
                before_layout(dock.parentWidget(), lambda: _tab_in(self.native_ref))
        return False


def mark_stage(widget, stage: int) -> None:
    """Tag a stage's widget with its number, so that it tabs itself in with
    the other stages whenever napari docks it.

    Parameters
    ----------
    widget : the stage's magicgui or Qt widget (called from its ``__init__``).
    stage : its number in the pipeline, 1–5.
    """
    native = getattr(widget, "native", widget)
    native.setProperty(STAGE_PROPERTY, int(stage))
    native.installEventFilter(_Follower(native))


# ------------------------------------------------------------ All stages


def open_all_stages(viewer, current: int = 1) -> dict:
    """Open the five stages of ``viewer`` as tabs of one panel.

    Parameters
    ----------
    viewer : napari.Viewer
    current : the stage (1–5) on top.

    Returns
    -------
    dict
        ``{stage number: widget}``; stages open already are reused (and shown
        again if closed from their menu entry), none is doubled.
    """
    widgets = {}
    for k, name in enumerate(STAGES, start=1):
        _, widgets[k] = viewer.window.add_plugin_dock_widget(PLUGIN, name, tabify=True)
    docks = {k: dock_of(getattr(w, "native", w)) for k, w in widgets.items()}
    for d in docks.values():
        if d is not None and _closed(d):
            d.show()
    window = next((d.parentWidget() for d in docks.values()
                   if d is not None and isinstance(d.parentWidget(), QMainWindow)), None)
    if window is not None:
        # after the five stages' own tabbing in, which is queued for the same moment
        before_layout(window, lambda: arrange(window, current=docks.get(current)))
    return widgets


class AllStagesWidget(QWidget):
    """*Plugins ▸ napari-grain3d ▸ All stages*: opens the five stages as tabs
    of one panel, in pipeline order, *1. Views* on top.  napari docks what a
    widget command returns, so this is a placeholder that takes its own dock
    out again before the window is laid out: what stays are the five tabs."""

    def __init__(self, napari_viewer):
        super().__init__()
        self.viewer = napari_viewer
        lay = QVBoxLayout(self)
        lab = QLabel("The five stages are open as tabs of one panel.")
        lab.setWordWrap(True)
        lay.addWidget(lab)
        self.stages = open_all_stages(napari_viewer)
        self.installEventFilter(self)

    def eventFilter(self, obj, event):          # noqa: N802 (Qt's name)
        if obj is self and event.type() == QEvent.Type.ParentChange:
            dock = dock_of(self)
            if dock is not None:
                dock.installEventFilter(self)
        elif isinstance(obj, QDockWidget) and event.type() == QEvent.Type.ParentChange \
                and isinstance(obj.parentWidget(), QMainWindow):
            ref = weakref.ref(self)
            before_layout(obj.parentWidget(),
                          lambda: (w := ref()) is not None and w._remove_own_dock())
        return False

    def _remove_own_dock(self):
        if not _alive(self):
            return
        dock = dock_of(self)
        if dock is None:
            return
        try:
            self.viewer.window.remove_dock_widget(dock)
        except (LookupError, RuntimeError, AttributeError, TypeError):
            dock.close()
