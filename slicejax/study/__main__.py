from slicejax.cli.study import main

raise SystemExit(main())
