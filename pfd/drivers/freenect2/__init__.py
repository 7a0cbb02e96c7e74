"""Where Kinect frames come from: libfreenect2 through pylibfreenect2, or recorded frames replayed."""
