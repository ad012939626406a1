"""Command-line glue for other simulators' file formats (BlueSky): ``torchrl-maf
export-bluesky`` and ``import-bluesky``. The transforms themselves live in
:mod:`storm_airspace.bluesky` (no torch); these modules only parse arguments and write files.
"""
