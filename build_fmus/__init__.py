"""Design -> FMUs and network.json (``builder.build_network``); network -> SSP 1.0 archive (``ssp.export_ssp``)."""
