# A point in 2D image or plane coordinates (pixels for image detections).
float64 x
float64 y
