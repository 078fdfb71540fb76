"""The ``surface`` builder: a closed triangulated surface file becomes a volume mesh."""
