"""The bottom layer every package may use: errors, paths to shipped files, file formats. Imports nothing of the project."""
