"""What a run writes: map rasters and the report, TUM / g2o files, NWB export, decoder plots, the run folder."""
