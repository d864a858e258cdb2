"""The command lines: arguments, config checks and exit codes around the stages.

Takes ``argv``; gives an exit status (0, 2 on a bad config, input or output folder, 130 on
Ctrl-C where a run can be resumed). Each module has one ``main(argv)``, run by the top-level
command modules: ``python -m torchmap.fit`` (:mod:`.fit`, also ``torchmap-fit``),
``torchmap.plot`` (:mod:`.plot`), ``torchmap.export`` (:mod:`.export`) and
``torchmap.record`` (:mod:`.record`, which imports no torch).
"""
