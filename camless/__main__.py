from camless.app.cli import main

raise SystemExit(main())
