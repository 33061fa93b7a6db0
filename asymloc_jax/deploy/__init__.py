"""Deployment: hloc HDF5 features / matches, the extract / match / export CLIs, OpenCV
conversion and OpenCV 5's cv2.XFeat, the on-disk feature cache, and localisation
against a teacher-built map. The Extractor API itself is asymloc_jax.models.extractor."""
