"""Calibration of a cell from measurements: the camera's intrinsics (`camera`), the
camera's pose on the flange (`hand_eye`, with `collect` driving the arm for the views),
the ring laser in the camera frame (`laser`), and a simulated cell's truth (`truth`).
The results are `vfd_hal.calibration.Calibration` sections: one format for measured and
simulated cells (docs: calibration)."""
