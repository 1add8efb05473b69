"""Benchmarks: each prints ratios against a floor measured in the same run.

One module per ``forethought bench`` suite: :mod:`.core`, :mod:`.service` (options in
:mod:`.service_args`, floors in :mod:`.floors`), :mod:`.client`, :mod:`.car_racing` and
:mod:`.scale` (its query part in :mod:`.scale_queries`); :mod:`.shipped` holds the world models
the benches ship. The command line is :mod:`forethought.cli`.
"""
