from mergeirl.cli import main

if __name__ == "__main__":  # guarded: worker processes (spawn) import this module again
    raise SystemExit(main())
