"""Deployment: the Extractor API, hloc HDF5 features/matches, the extract / match / export
CLIs, OpenCV conversion and the on-disk feature cache."""
