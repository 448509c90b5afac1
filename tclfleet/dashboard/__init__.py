"""The operator's view: a live fleet dashboard in the browser (``tclfleet dashboard``).

:mod:`.board` turns records into frames, :mod:`.live` hears a running fleet over Zenoh,
:mod:`.replay` reads a recorded one, :mod:`.server` serves the page (``static/``) and pushes frames
as server-sent events. Standard library and numpy only: it runs on a base install.
"""
