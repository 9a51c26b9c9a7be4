from slicejax.study.cli import main

raise SystemExit(main())
