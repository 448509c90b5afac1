"""tclbase: the layer every tclfleet package stands on, importing nothing of theirs.

Declarations (:mod:`tclbase.schema`: every config file, scenario and wire frame, read and checked
once), errors and the command-line policy (:mod:`tclbase.errors`, :mod:`tclbase.cliutil`), the
operating modes (:mod:`tclbase.modes`), run folders and atomic files (:mod:`tclbase.runfolder`,
:mod:`tclbase.atomic`), the bounded inbox (:mod:`tclbase.inbox`), key expressions
(:mod:`tclbase.keyexpr`), Zenoh sessions (:mod:`tclbase.zsession`) and neighbour graphs
(:mod:`tclbase.topology`). Above it: ``edge_agent`` < ``coordinator`` < ``tclfleet``
(``tests/test_import_graph.py``).
"""

__version__ = "0.1.0"
