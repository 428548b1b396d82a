"""The synthetic capture world (studio, monocular camera and tracker) that knows the truth; see ARCHITECTURE §9."""
