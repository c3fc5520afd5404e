"""The closed loop and what stands beside it: the master (measure → estimate → decide →
supervise → apply → advance → record), the recorder, sensors and plant events, the
safety supervisor and the progress display."""
