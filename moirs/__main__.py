from moirs.cli import main

raise SystemExit(main())
