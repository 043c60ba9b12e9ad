from oaworkstation.cli import main

raise SystemExit(main())
