"""The small vocabulary the processing packages share: marks and sub-pixel peaks."""
