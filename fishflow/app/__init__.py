"""What users touch: the command line, the run report and the interactive player."""
