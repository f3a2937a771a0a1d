"""``nvbm`` command line (placeholder, being written)."""
import sys
def main(argv=None) -> int:
    print("nvbm: under construction")
    return 0
if __name__ == "__main__":
    sys.exit(main())
