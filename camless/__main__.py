from camless.cli import main

raise SystemExit(main())
