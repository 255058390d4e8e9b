"""Which frame programs are asked for ahead, and when the visibility pass runs."""


def record_aheads(monkeypatch) -> list:
    """Patch `FrameProgram.ahead` and the mesh visibility pass to record, in order,
    `("ahead", type of the frame's vis, its shape, the FrameProgram)` and
    `("visibility",)`; returns the list they are appended to."""
    from phongfit import _prepare, _sources

    events = []
    real_ahead, real_vis = _prepare.FrameProgram.ahead, _sources._mesh_visibility

    def ahead(self, frame, *args):
        events.append(("ahead", type(frame.vis).__name__, tuple(frame.vis.shape), self))
        return real_ahead(self, frame, *args)

    def vis(*args, **kwargs):
        events.append(("visibility",))
        return real_vis(*args, **kwargs)

    monkeypatch.setattr(_prepare.FrameProgram, "ahead", ahead)
    monkeypatch.setattr(_sources, "_mesh_visibility", vis)
    return events
