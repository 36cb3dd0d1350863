import sys
from pathlib import Path

# --import-mode=importlib does not put test dirs on sys.path; the toy helpers live here.
sys.path.insert(0, str(Path(__file__).parent))
