"""Video files in and out (OpenCV to read, PyAV and OpenCV to write)."""
