"""BlueSky interop: our scenarios and policies in TU Delft's open ATM simulator.

* :mod:`.driver`: BlueSky in-process, our scenarios as its traffic, a policy of ours steering
  its aircraft (a shadow simulator builds the observations and judges the outcomes).
* :mod:`.crosscheck`: our dynamics and our MVP against BlueSky's.
* :mod:`.export`, :mod:`.import_`, :mod:`.fly`: the ``torchrl-maf export-bluesky``,
  ``import-bluesky`` and ``fly-bluesky`` commands (``import`` is a keyword, hence the
  underscore).

This file imports none of them: the driver and the cross-checks belong to the evaluation layer
and the commands to the top layer (tests/test_layering.py), and importing the package must
load neither. The ``.scn`` format itself lives below, in :mod:`storm_airspace.bluesky`
(numpy only). docs/bluesky.md is the user guide.
"""
