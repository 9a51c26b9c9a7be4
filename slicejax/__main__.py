from slicejax.cli import main

raise SystemExit(main())
