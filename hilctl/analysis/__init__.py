"""After the trial: scoring a log, reports and plots, replay, work loops, Aurora .ddf files."""
