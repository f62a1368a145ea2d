"""`python -m ovaf_app.native`: build (or find) the compiled kernels."""
from . import main

raise SystemExit(main())
