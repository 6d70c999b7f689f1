"""A recording and its files: the Session HDF5 format, the maze skeleton, tracking CSV, NWB and Neuralynx import."""
